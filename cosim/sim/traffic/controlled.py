"""Controlled agents: vehicles a controller drives through the kinematic model (DESIGN.md §5).

The ego and every controller-driven traffic vehicle are the same thing here: an `AgentGroup` holds the
agents one controller drives, in arrays (rows 0..n-1), as Waymax's state holds all objects with an
`is_controlled` mask.  Each agent

1. enters where and when the log has it (its first logged frame, or the episode's first frame if it is
   already on the road), and is added to SUMO as an externally moved vehicle (speed and lane-change
   mode 0);
2. follows its log for `CONTEXT` frames (2 s): its kinematic state is the log's (`cosim.sim.ego.log_states`),
   which is the context its controller conditions on;
3. is then driven by the controller: one `act` per group per step on the (n, 2) actions of all its acting
   agents, one array step of the kinematic model, one placement pass (`moveToXY` + `setPreviousSpeed`);
4. leaves at the end of the road (`exit_x`), when its log ends before it took over (or, for a controller
   that drives from the log, the expert, when its log ends), or when the episode's judge removes it (a
   crash with other traffic, or off-road).

Rows are kept in two blocks: rows [0, k) act (they have `CONTEXT` frames of history), rows [k, n) are
still following their logs.  The context of the acting rows is therefore a *view* of the ring buffers,
never a copy (for 150 agents a copy would be 34 MB per step).  The ring buffers hold 2·CONTEXT slots and
every frame is written twice (at s and s + CONTEXT, s = step mod CONTEXT), so the last CONTEXT frames,
oldest first, are the contiguous slots s+1 .. s+CONTEXT.  All groups of an episode share the step counter,
so rows keep their alignment when they move.

Speeds never go negative: a held brake stops the car (SUMO's vehicles never reverse; the paper's model
does not clamp, but nothing in the data reverses and a reversing car on a motorway is not a behaviour to
evaluate).  The clamp acts only at v + a0·dt < 0, so the log's own actions are reproduced unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cosim.sim.sumo import SumoSession, VehicleStates, sumo_angle
from cosim.sim.traffic.base import VCLASS_TYPES, install_routes_and_types, route_for
from cosim.sim.traffic.log import AgentLog, LogIndex
from ppuu import kinematics
from ppuu.control.base import requirements_of
from ppuu.observation import CENTRE, CONTEXT, FRONT, REAR, shift
from ppuu.raster_spec import DEFAULT_SPEC


def states_of(ids: Sequence[str], state: np.ndarray, length: np.ndarray, width: np.ndarray) -> VehicleStates:
    """`VehicleStates` (front-bumper reference, as SUMO reports) of kinematic states (n, 5)."""
    n = len(ids)
    # Copies, not views of `state`: the rows move (hand-over, removal) and step on after the read.
    heading = state[:, 2:4].copy()
    front = shift(state[:, :2], heading, length, REAR, FRONT)
    return VehicleStates(tuple(ids), front, heading, state[:, 4].copy(), np.zeros(n), length.copy(),
                         width.copy(), ("",) * n)


class AgentGroup:
    """The agents one controller drives (or the agent outside: the ego of the gymnasium env).

    `controller` may be None: the group's actions then come from outside (`set_actions`)."""

    def __init__(self, name: str, session: SumoSession, controller=None, *, keep_route: int = 2,
                 exit_x: float = np.inf, capacity: int = 4, spec=DEFAULT_SPEC) -> None:
        self.name = name
        """Provider name in records (the controller's name, or 'ego')."""
        self.session = session
        self.controller = controller
        self.requirements = requirements_of(controller)
        """What the group's controller needs (the ego's group, driven from outside, is told its driver's)."""
        self.keep_route = keep_route
        self.exit_x = exit_x
        """Agents whose front passes this x [m] leave (the end of the road)."""
        self.n = 0
        """Agents now."""
        self.k = 0
        """Of which acting (rows [0, k))."""
        self.ids: list[str] = []
        self.logs: list[AgentLog] = []
        self._spec = spec
        self._alloc(capacity)
        self.actions = np.zeros((0, 2))
        """(k, 2) the actions of rows [0, k) for the next step."""
        self.entered = 0
        """Agents that entered so far (the record's count of vehicles this provider drove)."""
        self.handed_over = 0
        """Agents that reached the controller."""
        self.handover_age = CONTEXT
        """Frames an agent follows its log before its controller takes over (at least CONTEXT: the
        context it conditions on is its last CONTEXT of them; the ego of a reference protocol follows
        its log longer, `cosim.runtime.protocols`)."""
        self._added_sumo: set[str] = set()

    def _alloc(self, cap: int) -> None:
        spec = self._spec
        self.cap = cap
        self.state = np.zeros((cap, 5))
        """(cap, 5) float64 kinematic states (rear centre x, y [m], unit heading, speed [m/s])."""
        self.length = np.zeros(cap)
        self.width = np.zeros(cap)
        self.age = np.zeros(cap, dtype=np.int64)
        """Frames of history each row has (its log frames, then its controlled ones)."""
        self.rasters = np.zeros((cap, 2 * CONTEXT, 4, spec.rows, spec.cols), dtype=np.uint8)
        self.history = np.zeros((cap, 2 * CONTEXT, 5), dtype=np.float32)

    def _grow(self) -> None:
        old = (self.state, self.length, self.width, self.age, self.rasters, self.history)
        n = self.n
        self._alloc(max(4, 2 * self.cap))
        for new, o in zip((self.state, self.length, self.width, self.age, self.rasters, self.history), old,
                          strict=True):
            new[:n] = o[:n]

    def _move(self, src: int, dst: int) -> None:
        if src == dst:
            return
        for a in (self.state, self.length, self.width, self.age, self.rasters, self.history):
            a[dst] = a[src]
        self.ids[dst] = self.ids[src]
        self.logs[dst] = self.logs[src]

    def _swap(self, i: int, j: int) -> None:
        if i == j:
            return
        for a in (self.state, self.length, self.width, self.age, self.rasters, self.history):
            a[[i, j]] = a[[j, i]]
        self.ids[i], self.ids[j] = self.ids[j], self.ids[i]
        self.logs[i], self.logs[j] = self.logs[j], self.logs[i]

    # -- membership -------------------------------------------------------------------------------

    def add(self, sumo_id: str, log: AgentLog, frame: int, length: float, width: float) -> bool:
        """A new agent at `frame` following `log` (False if the log has no state there)."""
        state = log.state_at(frame)
        if state is None:
            return False
        if self.n == self.cap:
            self._grow()
        i = self.n
        self.ids.append(sumo_id)
        self.logs.append(log)
        self.state[i] = state
        self.length[i], self.width[i] = length, width
        self.age[i] = 0
        self.n += 1
        self.entered += 1
        return True

    def remove(self, rows: Sequence[int]) -> list[str]:
        """Remove rows (from SUMO too); returns their ids.  Keeps acting rows first."""
        gone = []
        for r in sorted(set(int(r) for r in rows), reverse=True):
            sid = self.ids[r]
            gone.append(sid)
            if sid in self._added_sumo:
                self.session.sim.vehicle.remove(sid)
                self._added_sumo.discard(sid)
            last = self.n - 1
            if r < self.k:
                # Fill the hole from the end of the acting block, and that from the end of the rows.
                self._move(self.k - 1, r)
                if last != self.k - 1:
                    self._move(last, self.k - 1)
                self.k -= 1
            else:
                self._move(last, r)
            self.ids.pop()
            self.logs.pop()
            self.n -= 1
        # The actions of the removed rows were consumed by this step's `advance`; the next ones come
        # from the next `act`.
        self.actions = np.zeros((self.k, 2))
        return gone

    # -- the step ---------------------------------------------------------------------------------

    def advance(self, frame: int) -> list[int]:
        """States for `frame`: acting rows take one kinematic step with their actions, the others their
        log's state.  Returns the rows whose log ended before they took over (the caller removes them)."""
        k = self.k
        if k:
            if self.actions.shape != (k, 2):
                raise RuntimeError(f"group {self.name}: {k} acting agents but actions of shape "
                                   f"{self.actions.shape} (set_actions after every step)")
            nxt = kinematics.step(self.state[:k], self.actions)
            np.maximum(nxt[:, 4], 0.0, out=nxt[:, 4])  # no reversing (module docstring)
            self.state[:k] = nxt
        ended = []
        for r in range(k, self.n):
            s = self.logs[r].state_at(frame)
            if s is None:
                ended.append(r)
            else:
                self.state[r] = s
        return ended

    def place(self) -> None:
        """Put every agent where its state says (before the simulation step); first time: add it."""
        veh = self.session.sim.vehicle
        calls = self.session.calls
        keep = self.keep_route
        n = self.n
        if n == 0:
            return
        front = shift(self.state[:n, :2], self.state[:n, 2:4], self.length[:n], REAR, FRONT)
        angle = sumo_angle(self.state[:n, 2:4])
        angles = [float(angle)] if np.ndim(angle) == 0 else angle.tolist()
        for sid, (x, y), a, v, log, length, width in zip(
            self.ids, front.tolist(), angles, self.state[:n, 4].tolist(), self.logs,
            self.length[:n].tolist(), self.width[:n].tolist(), strict=True,
        ):
            if sid not in self._added_sumo:
                if sid == "ego":
                    vtype, route = "ego", "main"
                else:
                    vtype, route = VCLASS_TYPES.get(log.v_class, "car"), route_for(x, log.lane)
                veh.add(sid, route, typeID=vtype, depart="now", departSpeed="0")
                veh.setLength(sid, length)
                veh.setWidth(sid, width)
                veh.setSpeedMode(sid, 0)
                veh.setLaneChangeMode(sid, 0)
                self._added_sumo.add(sid)
            calls.move_to_xy(sid, "", -1, x, y, a, keep)
            calls.set_previous_speed(sid, max(v, 0.0))

    def centres(self, k: int) -> np.ndarray:
        """(k, 2) geometric centres [m] of rows [0, k), from their kinematic states."""
        return shift(self.state[:k, :2], self.state[:k, 2:4], self.length[:k], REAR, CENTRE)

    def observe(self) -> VehicleStates:
        """The agents' states now (front-bumper reference)."""
        n = self.n
        if n == 0:
            return VehicleStates.empty()
        return states_of(self.ids, self.state[:n], self.length[:n], self.width[:n])

    def append(self, step: int, rasters: np.ndarray) -> list[int]:
        """Record this step's rasters (n, 4, rows, cols) and states in the ring buffers; rows that now
        have CONTEXT frames join the acting block.  Returns the rows that just joined."""
        n = self.n
        s = step % CONTEXT
        st = self.state[:n].astype(np.float32)
        self.rasters[:n, s] = rasters
        self.rasters[:n, s + CONTEXT] = rasters
        self.history[:n, s] = st
        self.history[:n, s + CONTEXT] = st
        self.age[:n] += 1
        joined = []
        for r in range(self.k, n):
            if self.age[r] >= self.handover_age:
                self._swap(r, self.k)
                joined.append(self.k)
                self.k += 1
        self.handed_over += len(joined)
        return joined

    def context(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Views (k, CONTEXT, 4, rows, cols) uint8 and (k, CONTEXT, 5) float32 of the acting rows' last
        CONTEXT frames, oldest first (valid until the next `append`)."""
        w = step % CONTEXT + 1
        return self.rasters[: self.k, w : w + CONTEXT], self.history[: self.k, w : w + CONTEXT]

    def set_actions(self, actions: np.ndarray) -> None:
        """Actions (k, 2) of the acting rows for the next step."""
        self.actions = actions

    def leaving(self, frame: int) -> list[int]:
        """Rows that leave after this step: their front passed `exit_x` (the end of the road), or, for a
        controller that drives from the log (`Requirements.needs_log`, the expert), their log has no action at
        `frame`."""
        n = self.n
        if n == 0:
            return []
        front_x = shift(self.state[:n, :2], self.state[:n, 2:4], self.length[:n], REAR, FRONT)[:, 0]
        out = set(np.flatnonzero(front_x >= self.exit_x).tolist())
        if self.requirements.needs_log:
            out.update(r for r in range(self.k) if not np.isfinite(self.logs[r].action_at(frame)).all())
        return sorted(out)



class ControlledTraffic(AgentGroup):
    """A traffic provider whose vehicles a controller drives: the logged vehicles `vehicle_ids` enter as
    the log has them and become agents of this group."""

    def __init__(self, name: str, session: SumoSession, log: LogIndex, vehicle_ids, controller, *,
                 keep_route: int = 2, exit_x: float = np.inf) -> None:
        ids = np.unique(np.asarray(list(vehicle_ids), dtype=np.int64))
        super().__init__(name, session, controller, keep_route=keep_route, exit_x=exit_x,
                         capacity=max(4, min(len(ids), 64)))
        self.log = log
        self.vehicle_ids = ids
        self._rows = log.view(ids)
        self._seen: set[int] = set()
        install_routes_and_types(session)

    def enter(self, frame: int) -> int:
        """Add the group's vehicles that are in the log at `frame` and have not entered before (on the
        episode's first frame: every one already on the road).  Returns how many entered."""
        rows = self._rows.at(frame)
        count = 0
        for i in range(len(rows.vehicle_id)):
            vid = int(rows.vehicle_id[i])
            if vid in self._seen:
                continue
            self._seen.add(vid)
            count += self.add(str(vid), self.log.agent_log(vid), frame, float(rows.length[i]),
                              float(rows.width[i]))
        return count
