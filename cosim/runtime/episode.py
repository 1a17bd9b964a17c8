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
3. one judge for every acting agent (`cosim.runtime.judge.Judge.step`): one broad phase for all, then
oriented-box
   collisions of every controlled agent with every other vehicle (agent-agent and agent-other; SUMO's
   list is logged as a cross-check for the ego), off-road (a footprint corner outside the drivable
   area), success (the ego's front passes `success_x`), the log's end; that is the 'strict' protocol,
   and the key's `protocol` may name the reference code's instead for the ego (`cosim.runtime.protocols`: a
   later take-over, the rear at 323.8 m as the success line, pixel collisions of a shrunk footprint,
   reference-point off-road, no step cap).  Only the ego's outcome ends the episode: controlled traffic
   that crashes (into anything but the ego, whose crash is the ego's) or leaves the road is removed and
   counted (`traffic_collisions`, `traffic_off_road`), and traffic leaves at the end of the road;
4. one render call for every agent's raster (`EgoRenderer.render`, each agent excluded from its own
   view: the batched torch path, or with the ego alone the NumPy single-ego path), written into the
   groups' context ring buffers;
5. one observation builder (`Episode._observation`, with the one neighbour search
   `cosim.runtime.step.neighbours`) and one `act` per group on the (k, 2) actions of its k acting agents; the
   ego's observation is yielded to whoever drives it (`Episode.run`: the episode's controller; the
   gymnasium env: the agent).  A traffic agent whose action is not finite (NaN, inf) is removed as a
   crashed agent (`Judge.drop_bad_actions`), counted in `traffic_collisions` and named in
   `traffic_events` ('bad_action'); the episode goes on.  A bad action of the ego, or actions of the
   wrong shape, end the episode with an error.

Timing is a context manager (`StepClock`), so the loop reads as the loop.

The module map: this module is the loop (set-up, the step, the observation builder, the render call, the
record); `cosim.runtime.judge` the judge and its counters (and the success line, `SUCCESS_X` = 466.9 m: its
docstring says why); `cosim.runtime.step` the helpers of a step that hold no episode state (the vehicle set,
the neighbour search, the oracle's future, the trace labels, `StepClock`).

An episode ends at the first of: collision, off-road, success, `max_steps` (timeout), or the log running
out of frames (log_exhausted).  Under the reference protocols ('ppuu', 'v') the take-over, the success
line, the collision and off-road tests and the cap are theirs (`cosim.runtime.protocols`, whose docstring
defines them); under 'v' a pixel collision that is not also an ahead collision does not end the episode, but
makes its outcome 'collision' (V's success_rate) while `success_alt` says whether it arrived without an
ahead collision.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from cosim.runtime import protocols
from cosim.runtime.judge import SUCCESS_X, Judge
from cosim.runtime.results import EpisodeKey, EpisodeResult
from cosim.runtime.step import (
    LOG_CONTEXT,
    StepClock,
    StepTimings,
    controller_labels,
    merge_states,
    neighbours,
    oracle_future,
    stack_rows,
)
from cosim.sim.ego import EGO_ID
from cosim.sim.sumo import SumoConfig, SumoSession, VehicleStates, parse_sumo_overrides
from cosim.sim.traffic.base import PROVIDERS, TrafficMix, provider_class
from cosim.sim.traffic.controlled import AgentGroup, ControlledTraffic
from cosim.sim.traffic.log import LogIndex
from ppuu.control.base import requirements_of
from ppuu.kinematics import DT
from ppuu.observation import CENTRE, CONTEXT, FRONT, REAR, Observation, shift

# The episode's own names, and those its callers import from here that now live in `cosim.runtime.judge` (the
# success line) and `cosim.runtime.step` (the trace labels' suffix, the step's timing, the neighbour search).
__all__ = ["LOG_CONTEXT", "SUCCESS_X", "Episode", "EpisodeConfig", "EpisodeTrace", "StepClock", "StepTimings",
           "neighbours"]

EXIT_MARGIN = 10.0
"""Controlled traffic leaves when its front is this close [m] to the network's downstream end."""


@dataclass(frozen=True)
class EpisodeConfig:
    """How an episode runs, beyond its key."""

    max_steps: int | None = 1500
    """Controlled steps before a timeout (150 s); None: no cap, the log's end only (the reference
    protocols' rule, `cosim.runtime.protocols.default_max_steps`)."""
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
    `cosim.runtime.protocols.SUCCESS_REAR_X`)."""
    record_frames: bool = False
    """Keep every step's raster and the vehicle boxes (for videos); costs memory."""
    protocol_takeover: bool = True
    """Take over where the key's protocol says; False: after CONTEXT frames whatever the protocol (a
    scripted scenario, whose timing is its definition, keeps only the protocol's judge)."""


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


class Episode:
    """Runs one episode of `key` with `controller` in a `World` (network, map, renderer, log).

    traffic_controllers: controller per controller name of the traffic mix (built from the name with
    `cosim.runtime.controller_factory.build_traffic_controller` when not given)."""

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
        self.judge = Judge(world.roadmap, self.protocol, config.collision_tolerance, config.success_x)
        """The one judge of every acting agent, and the crash counters the record keeps."""
        self.trace = EpisodeTrace() if config.record_frames else None
        self.timings = StepTimings()
        self._steps = 0
        self._cost_inputs: list[tuple[np.ndarray, float]] = []
        self._speeds: list[float] = []
        self._ms_ctrl = 0.0
        self._ms_loop = 0.0
        self._traffic_agent_steps = 0  # controller-driven traffic agents acting, summed over the steps
        self._x_takeover: float | None = None
        self._final_x = float("nan")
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
    def pixel_collision(self) -> bool:
        """A pixel collision happened (protocol 'v', where it need not end the episode)."""
        return self.judge.pixel_collision

    @property
    def ahead_collision(self) -> bool:
        """V's geometric ahead collision happened (protocol 'v': success_alt is then False)."""
        return self.judge.ahead_collision

    @property
    def traffic_events(self) -> list[tuple]:
        """The controlled traffic vehicles removed, for inspection (`Judge.traffic_events`)."""
        return self.judge.traffic_events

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
            from cosim.runtime.controller_factory import build_traffic_controller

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
                    outcome, removed = self.judge.step(agents, everyone, offsets, session, frame)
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
                    self._traffic_agent_steps += g.k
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
            if name in PROVIDERS:
                providers.append(provider_class(name).for_episode(session, log, ids, cfg.keep_route))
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
        states = stack_rows([g.state[: g.n] for g in agents])
        lengths = stack_rows([g.length[: g.n] for g in agents])
        widths = stack_rows([g.width[: g.n] for g in agents])
        own = stack_rows([off + np.arange(k) for off, k in zip(offsets, n, strict=True)])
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
        action is not finite is removed (`Judge.drop_bad_actions`)."""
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
            actions = self.judge.drop_bad_actions(g, actions, finite, frame)
        g.set_actions(actions)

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
        judge = self.judge
        if self.protocol == "v":
            # V: success_rate needs no pixel collision at any step, success_rate_alt no ahead collision.
            success_alt = outcome == "success" and not judge.ahead_collision
            if judge.pixel_collision and outcome != "error":
                outcome = "collision"
        kind, other = judge.collision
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
            ms_controller=self._ms_ctrl / max(steps, 1), sumo_collisions=judge.sumo_collisions,
            final_x=final_x if np.isfinite(final_x) else 0.0, error=error,
            traffic_collisions=judge.traffic_collisions, traffic_off_road=judge.traffic_off_road,
            traffic_agent_steps=self._traffic_agent_steps,
            vehicles=",".join(f"{k}={v}" for k, v in sorted(vehicles.items())),
            success_alt=success_alt,
        )
