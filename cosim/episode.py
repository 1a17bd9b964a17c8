"""One episode: the co-simulation loop over a set of controlled agents, and its outcomes.

The loop owns the *controlled agents* (DESIGN.md §5): the ego (agent 0, an `AgentGroup` of one whose
actions come from the episode's controller or from outside) and every controller-driven traffic vehicle
(one `ControlledTraffic` group per controller named in the traffic mix).  Replayed and SUMO-driven
vehicles are traffic providers that the loop only places and observes.  The ego is not a code path but
an index: each step every vehicle is a row of one `VehicleStates` (`Episode._everyone`: the providers'
vehicles, the traffic groups' agents, the ego last), and the judge, the neighbour search, the
observation builder and the render call take the agents' rows of it.  Per step (frame f -> f+1):

1. every group advances its agents: the acting ones by one array step of the kinematic model with the
   actions of the last step, the others (still in their `CONTEXT` logged frames) to their log's state;
   traffic vehicles enter where and when the log has them;
2. every provider places its vehicles for f+1, every group its agents (one placement pass); SUMO steps;
3. one judge for every acting agent (`Episode._judge`): one broad phase for all, then oriented-box
   collisions of every controlled agent with every other vehicle (agent-agent and agent-other; SUMO's
   list is logged as a cross-check for the ego), off-road (a footprint corner outside the drivable
   area), success (the ego's front passes `success_x`), the log's end; that is the 'strict' protocol,
   and the key's `protocol` may name the reference code's instead for the ego (`cosim.protocols`: a
   later take-over, the rear at 323.8 m as the success line, pixel collisions of a shrunk footprint,
   reference-point off-road, no step cap).  Only the ego's outcome ends the episode: controlled traffic
   that crashes (into anything but the ego, whose crash is the ego's) or leaves the road is removed and
   counted (`traffic_collisions`, `traffic_off_road`), and traffic leaves at the end of the road;
4. one render call for every agent's raster (`EgoRenderer.render`, each agent excluded from its own
   view: the batched torch path, or with the ego alone the NumPy single-ego path), written into the
   groups' context ring buffers;
5. one observation builder (`Episode._observation`, with the one neighbour search `neighbours`) and one
   `act` per group on the (k, 2) actions of its k acting agents; the ego's observation is yielded to
   whoever drives it (`Episode.run`: the episode's controller; the gymnasium env: the agent).  A traffic
   agent whose action is not finite (NaN, inf) is removed as a crashed agent, counted in
   `traffic_collisions` and named in `traffic_events` ('bad_action'); the episode goes on.  A bad action
   of the ego, or actions of the wrong shape, end the episode with an error.

Timing is a context manager (`StepClock`), so the loop reads as the loop.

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
    """One `VehicleStates` of the parts' vehicles, in the parts' order (a single part is returned as is)."""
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


def _rows(blocks: list[np.ndarray]) -> np.ndarray:
    """The groups' row blocks as one array (a single block as it is: no copy per step for the ego alone)."""
    return blocks[0] if len(blocks) == 1 else np.concatenate(blocks)


def neighbours(centres: np.ndarray, own: np.ndarray, everyone: VehicleStates,
               radius: float = NEIGHBOUR_RADIUS) -> tuple[Neighbours, np.ndarray]:
    """The one neighbour search: the vehicles of `everyone` whose centre is within `radius` [m] of each
    of n agents' geometric centres (n, 2) [m], in `everyone`'s order, padded to the largest count m.
    own (n,): each agent's own index in `everyone` (never its own neighbour).  -> (Neighbours (n, m),
    their indices (n, m) into `everyone`; padding rows hold arbitrary indices, `valid` False)."""
    n = len(centres)
    if len(everyone) == 0 or n == 0:
        z = np.zeros((n, 0))
        nb = Neighbours(np.zeros((n, 0, 2)), np.zeros((n, 0, 2)), z, z, z, z.astype(bool))
        return nb, np.zeros((n, 0), dtype=np.int64)
    c = everyone.centre
    d = c[None] - centres[:, None]
    near = np.einsum("nvk,nvk->nv", d, d) < radius * radius
    near[np.arange(n), own] = False
    if n == 1:  # the same indices as the sort below, without it (the ego alone: every replay step)
        order = np.flatnonzero(near[0])[None]
        valid = np.ones(order.shape, dtype=bool)
    else:
        m = int(near.sum(1).max())
        order = np.argsort(~near, axis=1, kind="stable")[:, :m]  # the near ones first, in index order
        valid = np.take_along_axis(near, order, axis=1)
    return Neighbours(c[order], everyone.heading[order], everyone.speed[order], everyone.length[order],
                      everyone.width[order], valid), order


def oracle_future(log: LogIndex, ids: list[tuple], frame: int, horizon: int) -> Neighbours:
    """The log's states of each agent's neighbours `ids[a]` (vehicle ids, str) at frames
    frame+1..frame+horizon: arrays (n, T, m, ...), m the largest neighbour count; a neighbour absent from
    the log at a frame (or padding) is invalid there, with heading (1, 0), unit size and zero speed."""
    n, m = len(ids), max((len(i) for i in ids), default=0)
    centre = np.zeros((n, horizon, m, 2))
    heading = np.tile([1.0, 0.0], (n, horizon, m, 1))
    speed, length, width = np.zeros((n, horizon, m)), np.ones((n, horizon, m)), np.ones((n, horizon, m))
    valid = np.zeros((n, horizon, m), dtype=bool)
    for a, agent_ids in enumerate(ids):
        vids = np.array([int(i) for i in agent_ids], dtype=np.int64)
        order = {v: k for k, v in enumerate(vids.tolist())}
        sorted_ids = np.sort(vids)
        for t in range(horizon):
            rows = log.at(frame + 1 + t, sorted_ids)
            for r, vid in enumerate(rows.vehicle_id.tolist()):
                k = order[vid]
                centre[a, t, k] = shift(rows.front[r], rows.heading[r], rows.length[r], FRONT, CENTRE)
                heading[a, t, k] = rows.heading[r]
                speed[a, t, k], length[a, t, k], width[a, t, k] = rows.speed[r], rows.length[r], rows.width[r]
                valid[a, t, k] = True
    return Neighbours(centre, heading, speed, length, width, valid)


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


class StepClock:
    """The timing of one step as a context manager, so that the loop reads as the loop:
    `with clock("judge"): ...` adds the block's wall time [ms] to that part of the step (a part may be
    entered several times; blocks do not nest); `commit` adds the step's parts to a `StepTimings`."""

    __slots__ = ("start", "parts", "_part", "_t0")

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.parts = dict.fromkeys(STEP_PARTS, 0.0)
        self._part = ""
        self._t0 = 0.0

    def __call__(self, part: str) -> StepClock:
        self._part = part
        return self

    def __enter__(self) -> None:
        self._t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.parts[self._part] += (time.perf_counter() - self._t0) * 1e3

    def elapsed_ms(self) -> float:
        """Wall time [ms] since the step began."""
        return (time.perf_counter() - self.start) * 1e3

    def commit(self, timings: StepTimings) -> None:
        for part, ms in self.parts.items():
            setattr(timings, part, getattr(timings, part) + ms)
        timings.steps += 1


STEP_PARTS = tuple(f for f in StepTimings.__dataclass_fields__ if f != "steps")
"""The timed parts of a step (`StepTimings`' fields but the count)."""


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
        key, cfg, track = self.key, self.config, self.track
        k0 = self.start_frame - int(track.frames[0])
        if k0 < 0 or k0 + self.takeover_step + 1 >= len(track.frames):
            raise ValueError(f"start frame {self.start_frame} leaves no context for vehicle {key.vehicle_id}"
                             f" (protocol {self.protocol}: take-over {self.takeover_step} frames later)")
        assign = self._assignment()
        sumo_cfg = replace(parse_sumo_overrides(key.sumo, cfg.sumo), seed=key.seed)
        if requirements_of(self.controller).needs_oracle and any(p != "replay" for p in assign.values()):
            raise ValueError("the oracle predictor needs replay traffic (the log's future)")
        with SumoSession(self.world.net_file, config=sumo_cfg, gui=cfg.gui) as session:
            providers, agents = self._populate(session, assign)
            ego, traffic = agents[0], agents[1:]
            frame, step = self.start_frame, 0
            while True:
                clock = StepClock()
                controlled = step >= self.takeover_step  # the ego acts (ego.k == 1) from here on
                with clock("advance"):
                    exhausted = self._advance(agents, frame)
                if exhausted:
                    return "log_exhausted"
                with clock("place"):
                    for p in providers:
                        p.place(frame)
                    for g in (*traffic, ego):  # SUMO's result depends on the order of the moves
                        g.place()
                with clock("sumo"):
                    session.step()
                with clock("judge"):
                    parts = [p.observe() for p in providers]
                    everyone, offsets = self._everyone(parts, agents)
                    outcome, removed = self._judge(agents, everyone, offsets, session, frame)
                    if removed:
                        everyone, offsets = self._everyone(parts, agents)
                with clock("render"):
                    raster = self._render(agents, everyone, offsets, step)
                ego_front_x = float(shift(ego.state[0, :2], ego.state[0, 2:4], ego.length[0], REAR, FRONT)[0])
                self._record(step, raster, everyone, providers, parts, agents, ego_front_x, controlled)
                if outcome is not None or (cfg.max_steps is not None and self._steps >= cfg.max_steps):
                    if controlled:
                        self._ms_loop += clock.elapsed_ms()
                    return outcome if outcome is not None else "timeout"
                for g, off in zip(traffic, offsets[1:], strict=True):
                    self._act_traffic(g, off, everyone, step, frame, clock)
                obs = None
                if ego.k:
                    if self._x_takeover is None:
                        self._x_takeover = ego_front_x
                    with clock("observe"):
                        obs = self._observation(ego, offsets[0], everyone, step, frame, partial_expert=False)
                if controlled:
                    clock.commit(self.timings)
                    self._ms_loop += clock.elapsed_ms()
                if obs is not None:
                    action = np.asarray((yield obs), dtype=np.float64)
                    if action.shape != (1, 2) or not np.all(np.isfinite(action)):
                        raise ValueError(f"controller {key.controller!r} returned a bad action {action!r} "
                                         f"(expected a finite array of shape (1, 2))")
                    ego.set_actions(action)
                frame += 1
                step += 1

    def _populate(self, session: SumoSession, assign: dict[int, str]) -> tuple[list, list[AgentGroup]]:
        """The providers (replay, SUMO) and the controlled agents' groups: the ego's first (agent 0, a
        group of one whose actions come through `steps`), then one per traffic controller, by name."""
        cfg, log = self.config, self.log
        exit_x = float(self.world.roadmap.bounds[2]) - EXIT_MARGIN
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
        ego = AgentGroup(EGO_ID, session, None, keep_route=cfg.keep_route, capacity=1)
        ego.add(EGO_ID, log.agent_log(self.key.vehicle_id), self.start_frame, self.track.length,
                self.track.width)
        ego.entered = 0
        ego.handover_age = self.takeover_step
        ego.requirements = requirements_of(self.controller)
        self._providers, self._groups = providers, groups
        return providers, [ego] + groups

    def _advance(self, agents: list[AgentGroup], frame: int) -> bool:
        """Every agent's state for `frame` and the traffic that enters at it; True where the episode ends
        for want of log (the ego's track, or the log's last two frames, which carry no action: the expert
        and the oracle's future end there)."""
        ego = agents[0]
        if ego.advance(frame) or frame >= self.log.last_frame - 1:
            return True
        for g in agents[1:]:
            ended = g.advance(frame)
            if ended:
                g.remove(ended)
            g.enter(frame)
        return False

    @staticmethod
    def _everyone(parts: list[VehicleStates], agents: list[AgentGroup]) -> tuple[VehicleStates, list[int]]:
        """Every vehicle now: the providers' (`parts`), the traffic groups' agents, the ego last; and the
        index in it of each group's row 0 (in `agents`' order, so `offsets[0]` is the ego's row)."""
        traffic = [g.observe() for g in agents[1:]]
        everyone = merge_states(parts + traffic + [agents[0].observe()])
        offsets, i = [len(everyone) - 1], sum(len(p) for p in parts)
        for g in agents[1:]:
            offsets.append(i)
            i += g.n
        return everyone, offsets

    def _record(self, step: int, raster: np.ndarray, everyone: VehicleStates, providers: list,
                parts: list[VehicleStates], agents: list[AgentGroup], ego_front_x: float,
                controlled: bool) -> None:
        """The step's trace (videos) and, on controlled steps, what the record summarises."""
        ego = agents[0]
        if self.trace is not None:
            others = VehicleStates(everyone.ids[:-1], everyone.front[:-1], everyone.heading[:-1],
                                   everyone.speed[:-1], everyone.accel[:-1], everyone.length[:-1],
                                   everyone.width[:-1], everyone.lane_id[:-1])
            self.trace.rasters.append(raster)
            self.trace.boxes.append((others.centre, others.heading, others.length, others.width))
            self.trace.ego_boxes.append((ego.centres(1)[0], ego.state[0, 2:4].copy(), float(ego.length[0]),
                                         float(ego.width[0])))
            self.trace.labels.append(controller_labels(others, providers, parts, agents[1:]))
        if controlled:
            self._steps += 1
            self._speeds.append(float(ego.state[0, 4]))
            # Costs are computed in one batch at the end (or on demand, `last_costs`).
            self._cost_inputs.append((raster, float(ego.state[0, 4])))
            self._final_x = ego_front_x

    def _observation(self, g: AgentGroup, offset: int, everyone: VehicleStates, step: int, frame: int,
                     partial_expert: bool = True) -> Observation:
        """The one observation builder: group `g`'s k acting agents (rows [0, k), `everyone`'s rows
        offset..offset+k-1) at this step.  expert_action: the log's actions (k, 2), a row NaN where that
        agent's log has none; with `partial_expert` False (the ego, whose observation leaves the loop)
        None unless every row has one, so that a controller that needs it says so.  The oracle future
        where the group's controller needs it (`AgentGroup.requirements`)."""
        k = g.k
        need = g.requirements
        nb, index = neighbours(g.centres(k), offset + np.arange(k), everyone)
        lane_offset, lane_heading = self.world.lane_frame(g.state[:k, :2])
        rasters, states = g.context(step)
        expert = np.array([g.logs[r].action_at(frame) for r in range(k)], dtype=np.float64).reshape(k, 2)
        if not partial_expert and not np.isfinite(expert).all():
            expert = None
        oracle = None
        if need.needs_oracle:
            ids = [tuple(everyone.ids[i] for i in index[a][nb.valid[a]]) for a in range(k)]
            oracle = oracle_future(self.log, ids, frame, need.horizon)
        return Observation(rasters=rasters, states=states, length=g.length[:k].copy(),
                           width=g.width[:k].copy(), lane_offset=lane_offset, lane_heading=lane_heading,
                           neighbours=nb, expert_action=expert, oracle_future=oracle, ids=tuple(g.ids[:k]))

    def _render(self, agents: list[AgentGroup], everyone: VehicleStates, offsets: list[int],
                step: int) -> np.ndarray:
        """Every agent's raster of this step (one render call, each agent excluded from its own view)
        into its group's ring buffer; returns the ego's."""
        n = [g.n for g in agents]
        states = _rows([g.state[: g.n] for g in agents])
        lengths = _rows([g.length[: g.n] for g in agents])
        widths = _rows([g.width[: g.n] for g in agents])
        own = _rows([off + np.arange(k) for off, k in zip(offsets, n, strict=True)])
        centres = shift(states[:, :2], states[:, 2:4], lengths, REAR, CENTRE)
        out = self.world.renderer.render(centres, states[:, 2:4], lengths, widths, everyone, exclude=own)
        i = 0
        for g, k in zip(agents, n, strict=True):
            if k:
                joined = g.append(step, out[i : i + k])
                if joined and g.controller is not None:
                    g.controller.reset(tuple(g.ids[r] for r in joined))
                i += k
        return out[0]

    def _act_traffic(self, g: AgentGroup, offset: int, everyone: VehicleStates, step: int, frame: int,
                     clock: StepClock) -> None:
        """The group's one `act` on its acting agents; the actions apply in the next step.  An agent whose
        action is not finite is removed (`_drop_bad_actions`)."""
        k = g.k
        if k == 0:
            g.set_actions(np.zeros((0, 2)))
            return
        with clock("observe"):
            obs = self._observation(g, offset, everyone, step, frame)
        with clock("traffic_act"):
            actions = np.asarray(g.controller.act(obs), dtype=np.float64)
        if actions.shape != (k, 2):
            raise ValueError(f"traffic controller {g.name!r} returned actions of shape {actions.shape} "
                             f"for its {k} acting agents (expected ({k}, 2))")
        finite = np.isfinite(actions).all(axis=1)
        if not finite.all():
            actions = self._drop_bad_actions(g, actions, finite, frame)
        g.set_actions(actions)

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

    def _judge(self, agents: list[AgentGroup], everyone: VehicleStates, offsets: list[int],
               session: SumoSession, frame: int) -> tuple[str | None, bool]:
        """The one judge of the step just simulated, for every acting agent (the ego from its take-over,
        each traffic agent from its controller's): -> (the ego's outcome or None to go on, whether any
        traffic agent was removed).

        Broad phase for all agents at once (a window along and across the road, then bounding circles),
        so the exact tests run on the few pairs that could touch; an agent's own box is its kinematic
        state's, the others' boxes are their reported states.  The ego is judged against everyone under
        the key's protocol (strict: oriented boxes, footprint corners on the road, its front past the
        success line; 'ppuu' / 'v': `_judge_reference`).  Traffic agents are judged against everyone but
        the ego (a crash with the ego is the ego's), by the strict rules: every agent in a crash leaves
        (a provider's vehicle stays with its provider), as does one with a corner off the road or past
        its group's end (`AgentGroup.leaving`); the episode goes on."""
        ego, traffic = agents[0], agents[1:]
        if ego.k and any(EGO_ID in pair for pair in session.collisions()):
            self._sumo_collisions += 1  # SUMO's own list: a cross-check of the ego's collisions
        own = _rows([off + np.arange(g.k) for g, off in zip(agents, offsets, strict=True)])
        remove: set[int] = set()
        outcome = None
        if len(own):
            centres = _rows([g.centres(g.k) for g in agents])
            n_prov = len(everyone) - 1 - sum(g.n for g in traffic)
            outcome = self._judge_rows(ego, everyone, own, centres, n_prov, remove, frame)
        removed = False
        for g, off in zip(traffic, offsets[1:], strict=True):
            rows = {i - off for i in remove if off <= i < off + g.n} | set(g.leaving(frame))
            if rows:
                g.remove(sorted(rows))
                removed = True
        return outcome, removed

    def _judge_rows(self, ego: AgentGroup, everyone: VehicleStates, own: np.ndarray, centres: np.ndarray,
                    n_prov: int, remove: set[int], frame: int) -> str | None:
        """`_judge` on the acting agents, rows `own` (a,) of `everyone` (the ego's first where it acts),
        with geometric centres (a, 2) [m] from their kinematic states; `everyone`'s rows from n_prov on are
        controlled agents, the ego the last.  -> the ego's outcome; traffic agents to remove are added to
        `remove` (indices into `everyone`)."""
        a, e = len(own), int(ego.k)  # judged agents; e: 1 where the first of them is the ego
        heading, length, width = everyone.heading[own], everyone.length[own], everyone.width[own]
        c = everyone.centre
        d = c[None] - centres[:, None]  # (a, V, 2)
        cand = ((np.abs(d[..., 0]) < 0.5 * length[:, None] + CRASH_WINDOW_X)
                & (np.abs(d[..., 1]) < CRASH_WINDOW_Y))
        cand[np.arange(a), own] = False
        cand[e:, len(everyone) - 1] = False  # the ego (the last row, acting or not) is no traffic crash
        ai, b = np.nonzero(cand)  # row-major: per agent, the others in index order
        strict = self.protocol == "strict"
        outcome, ego_hit = None, False
        if len(ai):
            reach = 0.5 * (np.hypot(everyone.length[b], everyone.width[b]) + np.hypot(length[ai], width[ai]))
            dd = d[ai, b]
            close = dd[:, 0] * dd[:, 0] + dd[:, 1] * dd[:, 1] < reach * reach
            ai, b = ai[close], b[close]
            exact = ai >= (0 if strict else e)  # pairs the oriented-box test decides
            hit = np.zeros(len(ai), dtype=bool)
            if exact.any():
                s, o = ai[exact], b[exact]
                hit[exact] = collision.overlaps_pairs(
                    centres[s], heading[s], length[s], width[s], c[o], everyone.heading[o],
                    everyone.length[o], everyone.width[o], tolerance=self.config.collision_tolerance)
            if hit.any():
                ego_hit = self._crashes(ai, b, hit, own, e, strict, centres, heading, length, everyone,
                                        n_prov, remove, frame)
                outcome = "collision" if ego_hit else None
        if e and not strict:
            outcome = self._judge_reference(ego, everyone, b[ai == 0])
        # Off-road: a footprint corner outside the drivable area (the ego's test under 'strict' only, and
        # only where it did not crash; traffic agents that crashed have left already).
        test = [r for r in range(e, a) if int(own[r]) not in remove]
        if e and strict and not ego_hit:
            test.insert(0, 0)
        if test:
            t = np.array(test)
            corners = collision.box_corners(centres[t], heading[t], length[t], width[t])
            inside = self.world.roadmap.contains(corners.reshape(-1, 2)).reshape(-1, 4).all(1)
            for r in t[~inside].tolist():
                if r < e:
                    outcome = "off_road"
                    continue
                i = int(own[r])
                self._traffic_off_road += 1
                self.traffic_events.append((frame, "off_road", everyone.ids[i], *everyone.front[i].tolist()))
                remove.add(i)
        if e and strict and outcome is None:
            line = SUCCESS_X if self.config.success_x is None else self.config.success_x
            if shift(ego.state[0, :2], ego.state[0, 2:4], ego.length[0], REAR, FRONT)[0] >= line:
                outcome = "success"
        return outcome

    def _crashes(self, ai: np.ndarray, b: np.ndarray, hit: np.ndarray, own: np.ndarray, e: int, strict: bool,
                 centres: np.ndarray, heading: np.ndarray, length: np.ndarray, everyone: VehicleStates,
                 n_prov: int, remove: set[int], frame: int) -> bool:
        """The crashes among the pairs (agent ai[p] of the judged rows, row b[p] of `everyone`) that `hit`:
        the ego's first one (under 'strict') is its collision, classified and named; each pair of a
        traffic agent is counted once and its agents are added to `remove`.  -> whether the ego crashed."""
        ego_hit = False
        if e and strict:
            first = np.flatnonzero(hit & (ai == 0))
            if len(first):
                j = int(b[first[0]])
                kind = collision.classify(centres[0], heading[0], length[0], everyone.centre[j])
                self._collision = (kind, everyone.ids[j])
                ego_hit = True
        traffic_hits = hit & (ai >= e)
        pairs = {(min(x, y), max(x, y)) for x, y in zip(own[ai[traffic_hits]].tolist(),
                                                       b[traffic_hits].tolist(), strict=True)}
        for x, y in sorted(pairs):
            self._traffic_collisions += 1
            self.traffic_events.append((frame, "collision", (everyone.ids[x], everyone.ids[y]),
                                        *everyone.front[x].tolist()))
            # Every agent involved leaves (acting or still following its log); a replayed or SUMO-driven
            # vehicle stays with its provider.
            remove.update(i for i in (x, y) if i >= n_prov)
        return ego_hit

    def _judge_reference(self, ego: AgentGroup, others: VehicleStates, near: np.ndarray) -> str | None:
        """The judge of the reference protocols ('ppuu', 'v'; `cosim.protocols`): pixel collisions of the
        shrunk footprint (under 'v' ending the episode only together with an ahead collision),
        reference-point off-road, the rear at SUCCESS_REAR_X.  near: indices of `others` that passed the
        broad phase (`_judge`), in index order."""
        state = ego.state[0]
        centre = ego.centres(1)[0]
        heading = state[2:4]
        length, width = float(ego.length[0]), float(ego.width[0])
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
