"""One episode: the co-simulation loop over a set of controlled agents, and its outcomes.

The loop owns the *controlled agents* (DESIGN.md §5): the ego (agent 0, an `AgentGroup` of one whose
actions come from the episode's controller or from outside) and every controller-driven traffic vehicle
(one `ControlledTraffic` group per controller named in the traffic mix).  Replayed and SUMO-driven
vehicles are traffic providers that the loop only places and observes.  Per step (frame f -> f+1):

1. every group advances its agents: the acting ones by one array step of the kinematic model with the
   actions of the last step, the others (still in their `CONTEXT` logged frames) to their log's state;
   traffic vehicles enter where and when the log has them;
2. every provider places its vehicles for f+1, every group its agents (one placement pass); SUMO steps;
3. one judge for all agents: oriented-box collisions of every controlled agent with every other vehicle
   (agent-agent and agent-other; SUMO's list is logged as a cross-check for the ego), off-road (a
   footprint corner outside the drivable area), success (the ego's front passes `success_x`), the log's
   end; that is the 'strict' protocol, and the key's `protocol` may name the reference code's instead
   (`cosim.protocols`: a later take-over, the rear at 323.8 m as the success line, pixel collisions of
   a shrunk footprint, reference-point off-road, no step cap).  Only the ego's outcome ends the
   episode: controlled traffic that crashes (into anything) or leaves the road is removed and counted
   (`traffic_collisions`, `traffic_off_road`), and traffic leaves at the end of the road;
4. one batched render of every agent's raster (`Rasteriser.render` with each agent excluded from its own
   view; with the ego alone, the NumPy single-ego path), written into the groups' context ring buffers;
5. one `act` per group on the (k, 2) actions of its k acting agents; the ego's observation is yielded to
   whoever drives it (`Episode.run`: the episode's controller; the gymnasium env: the agent).  A traffic
   agent whose action is not finite (NaN, inf) is removed as a crashed agent, counted in
   `traffic_collisions` and named in `traffic_events` ('bad_action'); the episode goes on.  A bad action
   of the ego, or actions of the wrong shape, end the episode with an error.

Success line: the evaluated section ends where the log no longer fills the raster ahead: the log covers
x <= 503 m (the study area), the raster looks `RasterSpec.length / 2` = 36.1 m ahead of the ego's centre,
so beyond x = 503 - 36.1 = 466.9 m the ego would see empty road where the log has cars (PPUU uses the same
rule on its screen).  An episode ends at the first of: collision, off-road, success, `max_steps`
(timeout), or the log running out of frames (log_exhausted).  Under the reference protocols ('ppuu',
'v') the take-over, the success line, the collision and off-road tests and the cap are theirs
(`cosim.protocols`, whose docstring defines them); under 'v' a pixel collision that is not also an
ahead collision does not end the episode, but makes its outcome 'collision' (V's success_rate) while
`success_alt` says whether it arrived without an ahead collision.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from cosim import collision, protocols
from cosim.ego import EGO_ID
from cosim.results import EpisodeKey, EpisodeResult
from cosim.sumo import SumoConfig, SumoSession, VehicleStates, parse_sumo_overrides
from cosim.traffic.base import PROVIDERS, TrafficMix
from cosim.traffic.controlled import AgentGroup, ControlledTraffic
from cosim.traffic.log import LogIndex
from cosim.traffic.replay import ReplayProvider
from cosim.traffic.sumo_driven import SumoProvider
from ppuu.control.base import requirements_of
from ppuu.kinematics import DT
from ppuu.observation import CENTRE, CONTEXT, FRONT, REAR, Neighbours, Observation, shift
from ppuu.raster_spec import DEFAULT_SPEC

STUDY_END_X = 503.0
"""End of the NGSIM study area [m]."""
SUCCESS_X = STUDY_END_X - DEFAULT_SPEC.length / 2
"""The ego succeeds when its front passes this x [m] (see the module docstring)."""
NEIGHBOUR_RADIUS = 60.0
"""Vehicles whose centre is within this distance [m] of the ego's are its neighbours."""
EXIT_MARGIN = 10.0
"""Controlled traffic leaves when its front is this close [m] to the network's downstream end."""
CRASH_WINDOW_X = 15.0
"""Broad phase of the crash test: no vehicle is longer than 30 m, so a box whose centre is farther than
half the agent's length plus this [m] along x cannot touch it ..."""
CRASH_WINDOW_Y = 5.0
"""... nor one farther than this [m] across (the road runs along x)."""


@dataclass(frozen=True)
class EpisodeConfig:
    """How an episode runs, beyond its key."""

    max_steps: int | None = 1500
    """Controlled steps before a timeout (150 s); None: no cap, the log's end only (the reference
    protocols' rule, `cosim.protocols.default_max_steps`)."""
    collision_tolerance: float = 0.0
    """Boxes must overlap by more than this [m] on every axis to count as a crash."""
    sumo: SumoConfig = field(default_factory=SumoConfig)
    """SUMO options; the key's seed and its `sumo` overrides take precedence (so records say what ran)."""
    keep_route: int = 2
    """moveToXY keepRoute for externally driven vehicles (6 on nets with an HOV restriction)."""
    gui: bool = False
    """Run sumo-gui (through traci) to watch the episode."""
    success_x: float | None = None
    """The ego succeeds when its front passes this x [m] (scenarios may set inf: survive the timeout);
    None: the protocol's line (strict: the front at SUCCESS_X; 'ppuu' and 'v': the rear at
    `cosim.protocols.SUCCESS_REAR_X`)."""
    record_frames: bool = False
    """Keep every step's raster and the vehicle boxes (for videos); costs memory."""
    protocol_takeover: bool = True
    """Take over where the key's protocol says; False: after CONTEXT frames whatever the protocol (a
    scripted scenario, whose timing is its definition, keeps only the protocol's judge)."""


LOG_CONTEXT = " (log context)"
"""Suffix of a controlled traffic vehicle's label while it still follows its log (its first CONTEXT
frames, before its controller takes over)."""


@dataclass
class EpisodeTrace:
    """What a video needs: per step, the ego raster and every vehicle's box."""

    rasters: list = field(default_factory=list)
    boxes: list = field(default_factory=list)
    """Per step (centre (n, 2) [m], unit heading (n, 2), length (n,) [m], width (n,) [m]) of everyone
    but the ego."""
    ego_boxes: list = field(default_factory=list)
    labels: list = field(default_factory=list)
    """Per step, a tuple of n labels aligned with `boxes`: what drove each vehicle at that step (the
    provider name 'replay' / 'sumo', a traffic controller's name, or that name + LOG_CONTEXT)."""


def controller_labels(others: VehicleStates, providers: list, parts: list[VehicleStates],
                      groups: list[AgentGroup]) -> tuple[str, ...]:
    """What drove each vehicle of `others` at this step (EpisodeTrace.labels).  A group's row drove
    itself from its log until it had CONTEXT frames; it moves under its controller's action from the step
    after it joined, when its age (frames recorded, this step's included) first exceeds CONTEXT."""
    label: dict[str, str] = {}
    for p, part in zip(providers, parts, strict=True):
        label.update(dict.fromkeys(part.ids, p.name))
    for g in groups:
        for r in range(g.n):
            label[g.ids[r]] = g.name if g.age[r] > CONTEXT else g.name + LOG_CONTEXT
    return tuple(label.get(i, "?") for i in others.ids)


def merge_states(parts: list[VehicleStates]) -> VehicleStates:
    parts = [p for p in parts if len(p)]
    if not parts:
        return VehicleStates.empty()
    if len(parts) == 1:
        return parts[0]
    return VehicleStates(
        sum((p.ids for p in parts), ()),
        np.concatenate([p.front for p in parts]), np.concatenate([p.heading for p in parts]),
        np.concatenate([p.speed for p in parts]), np.concatenate([p.accel for p in parts]),
        np.concatenate([p.length for p in parts]), np.concatenate([p.width for p in parts]),
        sum((p.lane_id for p in parts), ()),
    )


def neighbours_many(centres: np.ndarray, own: np.ndarray, everyone: VehicleStates,
                    radius: float = NEIGHBOUR_RADIUS) -> Neighbours:
    """Neighbours (padded to the largest count m) of n agents with geometric centres (n, 2) [m] among
    `everyone`; own (n,): each agent's own index in `everyone` (excluded from its neighbours)."""
    n = len(centres)
    if len(everyone) == 0 or n == 0:
        z = np.zeros((n, 0))
        return Neighbours(np.zeros((n, 0, 2)), np.zeros((n, 0, 2)), z, z, z, z.astype(bool))
    c = everyone.centre
    d = c[None] - centres[:, None]
    near = np.einsum("nvk,nvk->nv", d, d) < radius * radius
    near[np.arange(n), own] = False
    m = int(near.sum(1).max())
    order = np.argsort(~near, axis=1, kind="stable")[:, :m]  # the near ones first, in index order
    valid = np.take_along_axis(near, order, axis=1)
    return Neighbours(c[order], everyone.heading[order], everyone.speed[order], everyone.length[order],
                      everyone.width[order], valid)


def neighbours_of(centre: np.ndarray, others: VehicleStates, radius: float = NEIGHBOUR_RADIUS) -> tuple:
    """(Neighbours with n=1, their ids) of the vehicles within `radius` of `centre`."""
    if len(others) == 0:
        z = np.zeros((1, 0))
        return Neighbours(np.zeros((1, 0, 2)), np.zeros((1, 0, 2)), z, z, z, z.astype(bool)), ()
    c = others.centre
    near = np.flatnonzero(np.linalg.norm(c - centre, axis=1) < radius)
    nb = Neighbours(
        c[near][None], others.heading[near][None], others.speed[near][None],
        others.length[near][None], others.width[near][None], np.ones((1, len(near)), dtype=bool),
    )
    return nb, tuple(others.ids[i] for i in near)


def oracle_future(log: LogIndex, ids: tuple, frame: int, horizon: int) -> Neighbours:
    """The log's positions of the vehicles `ids` at frames frame+1..frame+horizon: arrays (1, T, m, ...)."""
    m = len(ids)
    vids = np.array([int(i) for i in ids], dtype=np.int64)
    order = {v: k for k, v in enumerate(vids.tolist())}
    centre = np.zeros((horizon, m, 2))
    heading = np.tile([1.0, 0.0], (horizon, m, 1))
    speed, length, width = np.zeros((horizon, m)), np.ones((horizon, m)), np.ones((horizon, m))
    valid = np.zeros((horizon, m), dtype=bool)
    sorted_ids = np.sort(vids)
    for t in range(horizon):
        rows = log.at(frame + 1 + t, sorted_ids)
        for r, vid in enumerate(rows.vehicle_id.tolist()):
            k = order[vid]
            centre[t, k] = shift(rows.front[r], rows.heading[r], rows.length[r], FRONT, CENTRE)
            heading[t, k] = rows.heading[r]
            speed[t, k], length[t, k], width[t, k] = rows.speed[r], rows.length[r], rows.width[r]
            valid[t, k] = True
    return Neighbours(centre[None], heading[None], speed[None], length[None], width[None], valid[None])


@dataclass
class StepTimings:
    """Accumulated wall time [ms] of the parts of the controlled steps (the bench's breakdown)."""

    advance: float = 0.0
    """Kinematic steps, log states, traffic entries."""
    place: float = 0.0
    """Providers' and agents' placement (moveToXY, add, remove)."""
    sumo: float = 0.0
    """simulationStep."""
    judge: float = 0.0
    """Reading the providers' states, crash / off-road / exit tests, removals."""
    render: float = 0.0
    """The batched render and the ring buffers."""
    observe: float = 0.0
    """Observations: neighbours, lane frame, context views."""
    traffic_act: float = 0.0
    """The traffic controllers' `act` calls."""
    steps: int = 0


class Episode:
    """Runs one episode of `key` with `controller` in a `World` (network, map, renderer, log).

    traffic_controllers: controller per controller name of the traffic mix (built from the name with
    `cosim.controller_factory.build_traffic_controller` when not given)."""

    def __init__(self, world, key: EpisodeKey, controller, config: EpisodeConfig = EpisodeConfig(),
                 assignment: dict[int, str] | None = None, traffic_controllers: dict | None = None) -> None:
        self.world = world
        self.assignment = assignment
        """Provider name per vehicle id, overriding the key's traffic mix (scenarios)."""
        self.key = key
        self.controller = controller
        self.config = config
        self.traffic_controllers = traffic_controllers if traffic_controllers is not None else {}
        self.log: LogIndex = world.log(key.slot)
        self.track = self.log.track(key.vehicle_id)
        self.start_frame = int(self.track.frames[0] if key.start_frame is None else key.start_frame)
        self.protocol = protocols.check_protocol(key.protocol, "protocol")
        self.takeover_step = self._takeover_step()
        """Steps from the start frame the ego follows its log before its controller drives (CONTEXT, or
        under a reference protocol until 20 frames after its rear passed VALID_REAR_X)."""
        self.arrival = ""
        """The outcome the judge reached (under 'v' the record's outcome is 'collision' instead where a
        pixel collision happened on the way, `_result`)."""
        self.pixel_collision = False
        """A pixel collision happened (protocol 'v', where it need not end the episode)."""
        self.ahead_collision = False
        """V's geometric ahead collision happened (protocol 'v': success_alt is then False)."""
        self.trace = EpisodeTrace() if config.record_frames else None
        self.timings = StepTimings()
        self._steps = 0
        self._cost_inputs: list[tuple[np.ndarray, float]] = []
        self._speeds: list[float] = []
        self._ms_ctrl = 0.0
        self._ms_loop = 0.0
        self._sumo_collisions = 0
        self._x_takeover: float | None = None
        self._final_x = float("nan")
        self._collision = ("", "")
        self._traffic_collisions = 0
        self._traffic_off_road = 0
        self.traffic_events: list[tuple] = []
        """(frame, 'collision' | 'off_road' | 'bad_action', vehicle id(s), front x [m], front y [m]) of
        every controlled traffic vehicle removed (by the judge, or for a non-finite action), for inspection
        (the record keeps the counts)."""
        self._vehicles: dict[str, int] = {}
        self._groups: list[AgentGroup] = []
        self._providers: list = []

    def run(self, on_step: Callable[[int, int | None], None] | None = None) -> EpisodeResult:
        """Run to the end with the episode's controller.  on_step: called after every action with
        (controlled steps so far, the step cap or None): progress of a long episode (a planner at
        seconds per step), the caller's to throttle."""
        self.controller.reset((EGO_ID,))
        loop = self.steps()
        try:
            obs = next(loop)
            while True:
                t0 = time.perf_counter()
                action = self.controller.act(obs)
                self._ms_ctrl += (time.perf_counter() - t0) * 1e3
                obs = loop.send(action)
                if on_step is not None:
                    on_step(self._steps, self.config.max_steps)
        except StopIteration as stop:
            return self._result(stop.value)
        except Exception as exc:  # the batch survives a failed episode: the record carries the error
            loop.close()
            return self._result("error", error=f"{type(exc).__name__}: {exc}")

    @property
    def last_costs(self) -> dict:
        """PPUU costs of the last controlled step (empty before the first)."""
        if not self._cost_inputs:
            return {}
        raster, speed = self._cost_inputs[-1]
        costs = self.world.step_costs(raster[None], self.track.length, self.track.width, np.array([speed]))
        return {k: float(v[0]) for k, v in costs.items()}

    def result(self, outcome: str, error: str = "") -> EpisodeResult:
        """The record of an episode driven from outside (the gymnasium env)."""
        return self._result(outcome, error)

    # -- set-up -----------------------------------------------------------------------------------

    def _assignment(self) -> dict[int, str]:
        key = self.key
        if self.assignment is not None:
            return {v: p for v, p in self.assignment.items() if v != key.vehicle_id}
        mix = TrafficMix.parse(key.traffic, seed=key.seed)
        return mix.assign([v for v in self.log.tracks if v != key.vehicle_id])

    def _traffic_controller(self, name: str):
        if name not in self.traffic_controllers:
            from cosim.controller_factory import build_traffic_controller

            self.traffic_controllers[name] = build_traffic_controller(name, self.world)
        return self.traffic_controllers[name]

    # -- the loop ---------------------------------------------------------------------------------

    def steps(self):
        """The loop as a generator: yields the ego's `Observation` whenever its action is due, receives
        the action (shape (1, 2)) through `send`, and returns the outcome (StopIteration.value)."""
        key, cfg, log, track = self.key, self.config, self.log, self.track
        first = int(track.frames[0])
        k0 = self.start_frame - first
        if k0 < 0 or k0 + self.takeover_step + 1 >= len(track.frames):
            raise ValueError(f"start frame {self.start_frame} leaves no context for vehicle {key.vehicle_id}"
                             f" (protocol {self.protocol}: take-over {self.takeover_step} frames later)")
        assign = self._assignment()
        sumo_cfg = replace(parse_sumo_overrides(key.sumo, cfg.sumo), seed=key.seed)
        need = requirements_of(self.controller)
        horizon, needs_oracle = need.horizon, need.needs_oracle
        if needs_oracle and any(p != "replay" for p in assign.values()):
            raise ValueError("the oracle predictor needs replay traffic (the log's future)")
        exit_x = float(self.world.roadmap.bounds[2]) - EXIT_MARGIN
        tm = self.timings
        with SumoSession(self.world.net_file, config=sumo_cfg, gui=cfg.gui) as session:
            providers, groups = [], []
            for name in sorted(set(assign.values()), key=lambda n: (n not in PROVIDERS, n)):
                ids = [v for v, p in assign.items() if p == name]
                if name == "replay":
                    providers.append(ReplayProvider(session, log, ids, keep_route=cfg.keep_route))
                elif name == "sumo":
                    providers.append(SumoProvider(session, log, ids))
                else:
                    groups.append(ControlledTraffic(name, session, log, ids, self._traffic_controller(name),
                                                    keep_route=cfg.keep_route, exit_x=exit_x))
            self._providers, self._groups = providers, groups
            ego = AgentGroup(EGO_ID, session, None, keep_route=cfg.keep_route, capacity=1)
            ego.add(EGO_ID, log.agent_log(key.vehicle_id), self.start_frame, track.length, track.width)
            ego.entered = 0
            ego.handover_age = self.takeover_step
            frame = self.start_frame
            step = 0
            while True:
                t_step = time.perf_counter()
                controlled = step >= self.takeover_step
                if ego.advance(frame):
                    return "log_exhausted"
                if frame >= log.last_frame - 1:
                    # The log's last two frames carry no action (states come from displacements), so the
                    # expert, and the oracle's future, end here.
                    return "log_exhausted"
                for g in groups:
                    ended = g.advance(frame)
                    if ended:
                        g.remove(ended)
                    g.enter(frame)
                t1 = time.perf_counter()
                for p in providers:
                    p.place(frame)
                for g in groups:
                    g.place()
                ego.place()
                t2 = time.perf_counter()
                session.step()
                t3 = time.perf_counter()
                parts = [p.observe() for p in providers]
                others = merge_states(parts + [g.observe() for g in groups])  # everyone but the ego
                outcome = self._judge(ego, others, session, controlled)
                if groups and self._judge_traffic(groups, others, frame):
                    others = merge_states(parts + [g.observe() for g in groups])
                t4 = time.perf_counter()
                raster = self._render(ego, groups, others, step)
                t5 = time.perf_counter()
                if self.trace is not None:
                    self.trace.rasters.append(raster)
                    self.trace.boxes.append((others.centre, others.heading, others.length, others.width))
                    self.trace.ego_boxes.append((self._ego_centre(ego), ego.state[0, 2:4].copy(),
                                                 float(ego.length[0]), float(ego.width[0])))
                    self.trace.labels.append(controller_labels(others, providers, parts, groups))
                ego_front_x = float(shift(ego.state[0, :2], ego.state[0, 2:4], ego.length[0], REAR, FRONT)[0])
                if controlled:
                    self._steps += 1
                    self._speeds.append(float(ego.state[0, 4]))
                    # Costs are computed in one batch at the end (or on demand, `last_costs`).
                    self._cost_inputs.append((raster, float(ego.state[0, 4])))
                    self._final_x = ego_front_x
                if outcome is not None or (cfg.max_steps is not None and self._steps >= cfg.max_steps):
                    if controlled:
                        self._ms_loop += (time.perf_counter() - t_step) * 1e3
                    return outcome if outcome is not None else "timeout"
                if groups:
                    self._act_traffic(groups, ego, others, step, frame)
                t6 = time.perf_counter()
                obs = None
                if ego.k:
                    if self._x_takeover is None:
                        self._x_takeover = ego_front_x
                    obs = self._ego_observation(ego, others, step, frame, horizon, needs_oracle)
                t7 = time.perf_counter()
                if controlled:
                    tm.advance += (t1 - t_step) * 1e3
                    tm.place += (t2 - t1) * 1e3
                    tm.sumo += (t3 - t2) * 1e3
                    tm.judge += (t4 - t3) * 1e3
                    tm.render += (t5 - t4) * 1e3
                    tm.observe += (t7 - t6) * 1e3
                    tm.steps += 1
                    self._ms_loop += (t7 - t_step) * 1e3
                if obs is not None:
                    action = np.asarray((yield obs), dtype=np.float64)
                    if action.shape != (1, 2) or not np.all(np.isfinite(action)):
                        raise ValueError(f"controller {key.controller!r} returned a bad action {action!r} "
                                         f"(expected a finite array of shape (1, 2))")
                    ego.set_actions(action)
                frame += 1
                step += 1

    @staticmethod
    def _ego_centre(ego: AgentGroup) -> np.ndarray:
        return shift(ego.state[0, :2], ego.state[0, 2:4], ego.length[0], REAR, CENTRE)

    def _ego_observation(self, ego: AgentGroup, others: VehicleStates, step: int, frame: int, horizon: int,
                         needs_oracle: bool) -> Observation:
        centre = self._ego_centre(ego)
        nb, nb_ids = neighbours_of(centre, others)
        lane_offset, lane_heading = self.world.lane_frame(ego.state[:1, :2])
        rasters, states = ego.context(step)
        expert = ego.logs[0].action_at(frame)
        return Observation(
            rasters=rasters, states=states, length=ego.length[:1].copy(), width=ego.width[:1].copy(),
            lane_offset=lane_offset, lane_heading=lane_heading, neighbours=nb,
            expert_action=expert[None] if np.isfinite(expert).all() else None,
            oracle_future=oracle_future(self.log, nb_ids, frame, horizon) if needs_oracle else None,
            ids=(EGO_ID,),
        )

    def _render(self, ego: AgentGroup, groups: list[AgentGroup], others: VehicleStates,
                step: int) -> np.ndarray:
        """Every agent's raster of this step into its group's ring buffer; returns the ego's."""
        renderer = self.world.renderer
        n_traffic = sum(g.n for g in groups)
        if n_traffic == 0:
            raster = renderer.render_one(self._ego_centre(ego), ego.state[0, 2:4], float(ego.length[0]),
                                         float(ego.width[0]), others)
            ego.append(step, raster[None])
            return raster
        everyone = merge_states([others, ego.observe()])
        states = np.concatenate([ego.state[:1]] + [g.state[: g.n] for g in groups])
        lengths = np.concatenate([ego.length[:1]] + [g.length[: g.n] for g in groups])
        widths = np.concatenate([ego.width[:1]] + [g.width[: g.n] for g in groups])
        # Indices of the agents in `everyone` (others = providers, then the groups in order; ego last).
        n_prov = len(others) - n_traffic
        own = np.concatenate([[len(everyone) - 1], n_prov + np.arange(n_traffic)]).astype(np.int64)
        centres = shift(states[:, :2], states[:, 2:4], lengths, REAR, CENTRE)
        out = renderer.render(centres, states[:, 2:4], lengths, widths, everyone,
                              exclude=torch.from_numpy(own))
        ego.append(step, out[:1])
        i = 1
        for g in groups:
            if g.n:
                joined = g.append(step, out[i : i + g.n])
                if joined and g.controller is not None:
                    g.controller.reset(tuple(g.ids[r] for r in joined))
                i += g.n
        return out[0]

    def _act_traffic(self, groups: list[AgentGroup], ego: AgentGroup, others: VehicleStates, step: int,
                     frame: int) -> None:
        """One `act` per traffic group on its acting agents; the actions apply in the next step."""
        everyone = None
        offset = len(others) - sum(g.n for g in groups)
        for g in groups:
            k = g.k
            if k == 0:
                g.set_actions(np.zeros((0, 2)))
                offset += g.n
                continue
            t0 = time.perf_counter()
            if everyone is None:
                everyone = merge_states([others, ego.observe()])
            centres = shift(g.state[:k, :2], g.state[:k, 2:4], g.length[:k], REAR, CENTRE)
            nb = neighbours_many(centres, offset + np.arange(k), everyone)
            lane_offset, lane_heading = self.world.lane_frame(g.state[:k, :2])
            rasters, states = g.context(step)
            expert = np.stack([g.logs[r].action_at(frame) for r in range(k)])
            obs = Observation(rasters=rasters, states=states, length=g.length[:k].copy(),
                              width=g.width[:k].copy(), lane_offset=lane_offset, lane_heading=lane_heading,
                              neighbours=nb, expert_action=expert, ids=tuple(g.ids[:k]))
            t1 = time.perf_counter()
            actions = np.asarray(g.controller.act(obs), dtype=np.float64)
            t2 = time.perf_counter()
            if actions.shape != (k, 2):
                raise ValueError(f"traffic controller {g.name!r} returned actions of shape {actions.shape} "
                                 f"for its {k} acting agents (expected ({k}, 2))")
            n_before = g.n
            finite = np.isfinite(actions).all(axis=1)
            if not finite.all():
                actions = self._drop_bad_actions(g, actions, finite, frame)
            g.set_actions(actions)
            self.timings.observe += (t1 - t0) * 1e3
            self.timings.traffic_act += (t2 - t1) * 1e3
            offset += n_before  # `everyone` still holds the rows removed just now

    def _drop_bad_actions(self, g: AgentGroup, actions: np.ndarray, finite: np.ndarray,
                          frame: int) -> np.ndarray:
        """Remove group `g`'s acting agents whose action row is not finite, as crashed agents (counted in
        `traffic_collisions`, each named in `traffic_events`); -> the actions (k', 2) of the rows left, in
        their new row order."""
        by_id = {g.ids[r]: actions[r] for r in np.flatnonzero(finite).tolist()}
        bad = np.flatnonzero(~finite).tolist()
        for r in bad:
            front = shift(g.state[r, :2], g.state[r, 2:4], g.length[r], REAR, FRONT)
            self._traffic_collisions += 1
            self.traffic_events.append((frame, "bad_action", g.ids[r], *np.asarray(front, float).tolist()))
        g.remove(bad)
        return np.array([by_id[g.ids[r]] for r in range(g.k)], dtype=np.float64).reshape(g.k, 2)

    def _takeover_step(self) -> int:
        """`takeover_step` of the key's protocol (ValueError where the ego's rear never gets there)."""
        if self.protocol == "strict" or not self.config.protocol_takeover:
            return CONTEXT
        k0 = self.start_frame - int(self.track.frames[0])
        first_valid = protocols.takeover_index(self.track.rear[:, 0], max(k0, 0))
        if first_valid is None:
            raise ValueError(f"vehicle {self.key.vehicle_id}: its rear never passes x = "
                             f"{protocols.VALID_REAR_X:.1f} m, where protocol {self.protocol} starts "
                             f"counting its {CONTEXT} context frames")
        return max(CONTEXT, first_valid - k0 + CONTEXT)

    def _judge(self, ego: AgentGroup, others: VehicleStates, session: SumoSession, controlled: bool):
        """The ego's outcome of the step just simulated, or None to go on."""
        if not controlled:
            return None
        if any(EGO_ID in pair for pair in session.collisions()):
            self._sumo_collisions += 1
        if self.protocol != "strict":
            return self._judge_reference(ego, others)
        centre = self._ego_centre(ego)
        heading = ego.state[0, 2:4]
        length, width = float(ego.length[0]), float(ego.width[0])
        near = self._near(centre, length, width, others)
        if len(near):
            hit = collision.overlaps(centre, heading, length, width, others.centre[near],
                                     others.heading[near], others.length[near], others.width[near],
                                     tolerance=self.config.collision_tolerance)
            if hit.any():
                j = near[np.flatnonzero(hit)[0]]
                kind = collision.classify(centre, heading, length, others.centre[j])
                self._collision = (kind, others.ids[j])
                return "collision"
        corners = collision.box_corners(centre[None], heading[None], length, width)[0]
        if not self.world.roadmap.contains(corners).all():
            return "off_road"
        line = SUCCESS_X if self.config.success_x is None else self.config.success_x
        if shift(ego.state[0, :2], heading, length, REAR, FRONT)[0] >= line:
            return "success"
        return None

    def _near(self, centre: np.ndarray, length: float, width: float, others: VehicleStates) -> np.ndarray:
        """Indices of `others` that could touch a box of this size at `centre` (the judge's broad phase: a
        cheap window first, then bounding circles, so the exact box test runs only on the few vehicles
        that could touch)."""
        if not len(others):
            return np.zeros(0, dtype=np.int64)
        d = others.centre - centre
        near = np.flatnonzero((np.abs(d[:, 0]) < 0.5 * length + CRASH_WINDOW_X)
                              & (np.abs(d[:, 1]) < CRASH_WINDOW_Y))
        if len(near):
            reach = 0.5 * (np.hypot(others.length[near], others.width[near]) + np.hypot(length, width))
            dn = d[near]
            near = near[dn[:, 0] * dn[:, 0] + dn[:, 1] * dn[:, 1] < reach * reach]
        return near

    def _judge_reference(self, ego: AgentGroup, others: VehicleStates):
        """The judge of the reference protocols ('ppuu', 'v'; `cosim.protocols`): pixel collisions of the
        shrunk footprint (under 'v' ending the episode only together with an ahead collision),
        reference-point off-road, the rear at SUCCESS_REAR_X."""
        state = ego.state[0]
        centre = self._ego_centre(ego)
        heading = state[2:4]
        length, width = float(ego.length[0]), float(ego.width[0])
        near = self._near(centre, length, width, others)
        if len(near):
            pixel = collision.pixel_collisions(centre, heading, length, width, float(state[4]),
                                               others.centre[near], others.heading[near],
                                               others.length[near], others.width[near])
            if pixel.any():
                j = near[np.flatnonzero(pixel)[0]]
                if not self.pixel_collision:
                    self._collision = (collision.classify(centre, heading, length, others.centre[j]),
                                       others.ids[j])
                self.pixel_collision = True
                if self.protocol == "ppuu":
                    return "collision"
            rears = shift(others.front[near], others.heading[near], others.length[near], FRONT, REAR)
            ahead = collision.ahead_collisions(state[:2], length, width, rears, others.length[near],
                                               others.width[near])
            if ahead.any():
                self.ahead_collision = True
                if pixel.any():
                    self._collision = ("ahead", others.ids[near[np.flatnonzero(ahead)[0]]])
                    return "collision"
        if not self.world.roadmap.contains(state[None, :2]).all():
            return "off_road"
        if self.config.success_x is None:
            if state[0] > protocols.SUCCESS_REAR_X:
                return "success"
        elif shift(state[:2], heading, length, REAR, FRONT)[0] >= self.config.success_x:
            return "success"
        return None

    def _judge_traffic(self, groups: list[AgentGroup], others: VehicleStates, frame: int) -> bool:
        """Crashes, off-road and exits of the controlled traffic: the agents involved are removed and the
        events counted (the episode goes on).  The ego's own crashes are the ego's judge's.  True if any
        agent was removed."""
        n_traffic = sum(g.n for g in groups)
        if n_traffic == 0:
            return False
        n_prov = len(others) - n_traffic
        # Global index (into `others`) -> (group, row) of every agent; the controlled ones are judged.
        owner = []
        for gi, g in enumerate(groups):
            owner += [(gi, r) for r in range(g.n)]
        ctrl = np.array([n_prov + j for j, (gi, r) in enumerate(owner) if r < groups[gi].k], dtype=np.int64)
        remove: set[int] = set()
        if len(ctrl):
            c = others.centre
            d = c[None] - c[ctrl][:, None]  # (a, V, 2)
            la = others.length[ctrl]
            cand = ((np.abs(d[..., 0]) < 0.5 * la[:, None] + CRASH_WINDOW_X)
                    & (np.abs(d[..., 1]) < CRASH_WINDOW_Y))
            cand[np.arange(len(ctrl)), ctrl] = False
            ai, bi = np.nonzero(cand)
            if len(ai):
                a, b = ctrl[ai], bi
                reach = 0.5 * (np.hypot(others.length[a], others.width[a]) + np.hypot(others.length[b],
                                                                                      others.width[b]))
                dd = c[b] - c[a]
                keep = np.einsum("pk,pk->p", dd, dd) < reach * reach
                a, b = a[keep], b[keep]
                hit = collision.overlaps_pairs(c[a], others.heading[a], others.length[a], others.width[a],
                                               c[b], others.heading[b], others.length[b], others.width[b],
                                               tolerance=self.config.collision_tolerance)
                hits = zip(a[hit].tolist(), b[hit].tolist(), strict=True)
                pairs = {(min(x, y), max(x, y)) for x, y in hits}
                for x, y in sorted(pairs):
                    self._traffic_collisions += 1
                    self.traffic_events.append((frame, "collision", (others.ids[x], others.ids[y]),
                                                *others.front[x].tolist()))
                    # Every agent involved leaves (acting or still following its log); a replayed or
                    # SUMO-driven vehicle stays with its provider.
                    remove.update(i for i in (x, y) if i >= n_prov)
            # Off-road: a footprint corner outside the drivable area.
            alive = np.array([i for i in ctrl.tolist() if i not in remove], dtype=np.int64)
            if len(alive):
                corners = collision.box_corners(c[alive], others.heading[alive], others.length[alive],
                                                others.width[alive])
                inside = self.world.roadmap.contains(corners.reshape(-1, 2)).reshape(-1, 4).all(1)
                for i in alive[~inside].tolist():
                    self._traffic_off_road += 1
                    self.traffic_events.append((frame, "off_road", others.ids[i], *others.front[i].tolist()))
                    remove.add(i)
        by_group: dict[int, list[int]] = {}
        for i in remove:
            gi, r = owner[i - n_prov]
            by_group.setdefault(gi, []).append(r)
        for gi, g in enumerate(groups):
            rows = set(by_group.get(gi, [])) | set(g.leaving(frame))
            if rows:
                g.remove(sorted(rows))
                by_group[gi] = sorted(rows)
        return bool(by_group)

    def _result(self, outcome: str, error: str = "") -> EpisodeResult:
        steps = self._steps
        if self._cost_inputs:
            costs = self.world.step_costs(np.stack([r for r, _ in self._cost_inputs]), self.track.length,
                                          self.track.width, np.array([v for _, v in self._cost_inputs]))
            mean = lambda k: float(np.mean(costs[k]))  # noqa: E731
        else:
            mean = lambda k: 0.0  # noqa: E731
        x0, final_x = self._x_takeover, self._final_x
        self.arrival = outcome
        success_alt = outcome == "success"
        if self.protocol == "v":
            # V: success_rate needs no pixel collision at any step, success_rate_alt no ahead collision.
            success_alt = outcome == "success" and not self.ahead_collision
            if self.pixel_collision and outcome != "error":
                outcome = "collision"
        kind, other = self._collision
        vehicles = {p.name: p.entered for p in self._providers}
        for g in self._groups:
            vehicles[g.name] = vehicles.get(g.name, 0) + g.entered
        return EpisodeResult.from_key(
            self.key, start_frame=self.start_frame,
            outcome=outcome, success=outcome == "success", collision=kind, collision_with=str(other),
            off_road=self.arrival == "off_road", steps=steps, time_s=round(steps * DT, 1),
            distance_m=float(final_x - x0) if x0 is not None and steps else 0.0,
            mean_speed=float(np.mean(self._speeds)) if steps else 0.0,
            cost_proximity=mean("proximity"), cost_lane=mean("lane"), cost_offroad=mean("offroad"),
            ms_per_step=(self._ms_loop + self._ms_ctrl) / max(steps, 1),
            ms_controller=self._ms_ctrl / max(steps, 1), sumo_collisions=self._sumo_collisions,
            final_x=final_x if np.isfinite(final_x) else 0.0, error=error,
            traffic_collisions=self._traffic_collisions, traffic_off_road=self._traffic_off_road,
            vehicles=",".join(f"{k}={v}" for k, v in sorted(vehicles.items())),
            success_alt=success_alt,
        )
