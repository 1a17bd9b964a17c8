"""One episode: the co-simulation loop and its outcomes.

Per step (frame f -> f+1):

1. the controller acts on the observation of frame f (after the ego's `CONTEXT` logged frames);
2. the ego's kinematic state advances; every traffic provider places its vehicles for f+1; the ego is
   placed; SUMO steps;
3. the new state is read: our oriented-box collision test (SUMO's list logged as a cross-check), the
   off-road test (a footprint corner outside the drivable area), success (the ego's front passes
   `success_x`), the log's end; the ego raster is rendered and the per-step PPUU costs computed.

Success line: the evaluated section ends where the log no longer fills the raster ahead: the log covers
x <= 503 m (the study area), the raster looks `RasterSpec.length / 2` = 36.1 m ahead of the ego's centre,
so beyond x = 503 - 36.1 = 466.9 m the ego would see empty road where the log has cars (PPUU uses the same
rule on its screen).  An episode ends at the first of: collision, off-road, success, `max_steps`
(timeout), or the log running out of frames (log_exhausted).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from cosim import collision
from cosim.ego import EgoVehicle, log_actions, log_states
from cosim.results import EpisodeKey, EpisodeResult, code_version
from cosim.sumo import SumoConfig, SumoSession, VehicleStates, parse_sumo_overrides
from cosim.traffic.base import TrafficMix
from cosim.traffic.log import LogIndex
from cosim.traffic.replay import ReplayProvider
from cosim.traffic.sumo_driven import SumoProvider
from ppuu.observation import CONTEXT, Neighbours, Observation
from ppuu.raster_spec import DEFAULT_SPEC

STUDY_END_X = 503.0
"""End of the NGSIM study area [m]."""
SUCCESS_X = STUDY_END_X - DEFAULT_SPEC.length / 2
"""The ego succeeds when its front passes this x [m] (see the module docstring)."""
NEIGHBOUR_RADIUS = 60.0
"""Vehicles whose centre is within this distance [m] of the ego's are its neighbours."""


@dataclass(frozen=True)
class EpisodeConfig:
    """How an episode runs, beyond its key."""

    max_steps: int = 1500
    """Controlled steps before a timeout (150 s)."""
    collision_tolerance: float = 0.0
    """Boxes must overlap by more than this [m] on every axis to count as a crash."""
    sumo: SumoConfig = field(default_factory=SumoConfig)
    """SUMO options; the key's seed and its `sumo` overrides take precedence (so records say what ran)."""
    keep_route: int = 2
    """moveToXY keepRoute for externally driven vehicles (6 on nets with an HOV restriction)."""
    gui: bool = False
    """Run sumo-gui (through traci) to watch the episode."""
    success_x: float = SUCCESS_X
    """The ego succeeds when its front passes this x [m] (scenarios may set inf: survive the timeout)."""
    record_frames: bool = False
    """Keep every step's raster and the vehicle boxes (for videos); costs memory."""


@dataclass
class EpisodeTrace:
    """What a video needs: per step, the ego raster and every vehicle's box."""

    rasters: list = field(default_factory=list)
    boxes: list = field(default_factory=list)
    ego_boxes: list = field(default_factory=list)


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
            centre[t, k] = rows.front[r] - 0.5 * rows.length[r] * rows.heading[r]
            heading[t, k] = rows.heading[r]
            speed[t, k], length[t, k], width[t, k] = rows.speed[r], rows.length[r], rows.width[r]
            valid[t, k] = True
    return Neighbours(centre[None], heading[None], speed[None], length[None], width[None], valid[None])


class Episode:
    """Runs one episode of `key` with `controller` in a `World` (network, map, renderer, log)."""

    def __init__(self, world, key: EpisodeKey, controller, config: EpisodeConfig = EpisodeConfig(),
                 assignment: dict[int, str] | None = None) -> None:
        self.world = world
        self.assignment = assignment
        """Provider name per vehicle id, overriding the key's traffic mix (scenarios)."""
        self.key = key
        self.controller = controller
        self.config = config
        self.log: LogIndex = world.log(key.slot)
        self.track = self.log.track(key.vehicle_id)
        self.start_frame = int(self.track.frames[0] if key.start_frame is None else key.start_frame)
        self.trace = EpisodeTrace() if config.record_frames else None
        self._steps = 0
        self._cost_inputs: list[tuple[np.ndarray, float]] = []
        self._speeds: list[float] = []
        self._ms_ctrl = 0.0
        self._ms_loop = 0.0
        self._sumo_collisions = 0
        self._x_takeover: float | None = None
        self._final_x = float("nan")
        self._collision = ("", "")
        self.context_rasters: deque = deque(maxlen=CONTEXT)
        """The last CONTEXT ego rasters (4, 117, 24) uint8, oldest first."""
        self.context_states: deque = deque(maxlen=CONTEXT)
        """The last CONTEXT ego states (5,) float32."""

    def run(self) -> EpisodeResult:
        """Run to the end with the episode's controller."""
        self.controller.reset(1)
        loop = self.steps()
        try:
            obs = next(loop)
            while True:
                t0 = time.perf_counter()
                action = self.controller.act(obs)
                self._ms_ctrl += (time.perf_counter() - t0) * 1e3
                obs = loop.send(action)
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

    def result(self, outcome: str) -> EpisodeResult:
        """The record of an episode driven from outside (the gymnasium env)."""
        return self._result(outcome)

    # -- the loop ---------------------------------------------------------------------------------

    def steps(self):
        """The loop as a generator: yields an `Observation` whenever an action is due, receives the
        action (n=1, shape (1, 2)) through `send`, and returns the outcome (StopIteration.value)."""
        key, cfg, log, track = self.key, self.config, self.log, self.track
        first = int(track.frames[0])
        k0 = self.start_frame - first
        if k0 < 0 or k0 + CONTEXT + 1 >= len(track.frames):
            raise ValueError(f"start frame {self.start_frame} leaves no context for vehicle {key.vehicle_id}")
        ego_log = log_states(track.rear, track.heading)  # (T-1, 5): state at track.frames[i]
        ego_actions = log_actions(ego_log)  # (T-2, 2): action at track.frames[i]
        if self.assignment is not None:
            assign = {v: p for v, p in self.assignment.items() if v != key.vehicle_id}
        else:
            mix = TrafficMix.parse(key.traffic, seed=key.seed)
            assign = mix.assign([v for v in log.tracks if v != key.vehicle_id])
        sumo_cfg = replace(parse_sumo_overrides(key.sumo, cfg.sumo), seed=key.seed)
        with SumoSession(self.world.net_file, config=sumo_cfg, gui=cfg.gui) as session:
            providers = []
            for name, cls in (("replay", ReplayProvider), ("sumo", SumoProvider)):
                ids = [v for v, p in assign.items() if p == name]
                if ids:
                    kwargs = {"keep_route": cfg.keep_route} if name == "replay" else {}
                    providers.append(cls(session, log, ids, **kwargs))
            ego = EgoVehicle(session, track.length, track.width, keep_route=cfg.keep_route)
            rasters = self.context_rasters
            states = self.context_states
            horizon = int(getattr(self.controller, "horizon", 0))
            needs_oracle = bool(getattr(self.controller, "needs_oracle", False))
            if needs_oracle and any(p.name != "replay" for p in providers):
                raise ValueError("the oracle predictor needs replay traffic (the log's future)")
            frame = self.start_frame
            step = 0
            action = None
            while True:
                t_step = time.perf_counter()
                i = frame - first
                controlled = step >= CONTEXT
                if controlled:
                    ego.apply(action)
                else:
                    if i >= len(ego_log):
                        return "log_exhausted"
                    ego.state = ego_log[i].copy()
                if frame >= log.last_frame - 1:
                    # The log's last two frames carry no action (states come from displacements), so the
                    # expert, and the oracle's future, end here.
                    return "log_exhausted"
                for p in providers:
                    p.place(frame)
                ego.place()
                session.step()
                world_state = merge_states([p.observe() for p in providers])
                outcome = self._judge(ego, world_state, session, controlled)
                raster = self.world.renderer.render_one(ego.centre, ego.heading, ego.length, ego.width,
                                                        world_state)
                rasters.append(raster)
                states.append(ego.state.astype(np.float32))
                if self.trace is not None:
                    self.trace.rasters.append(raster)
                    self.trace.boxes.append((world_state.centre, world_state.heading,
                                             world_state.length, world_state.width))
                    self.trace.ego_boxes.append((ego.centre.copy(), ego.heading.copy(), ego.length,
                                                 ego.width))
                if controlled:
                    self._steps += 1
                    self._speeds.append(float(ego.state[4]))
                    # Costs are computed in one batch at the end (or on demand, `last_costs`).
                    self._cost_inputs.append((raster, float(ego.state[4])))
                    self._final_x = float(ego.front[0])
                    self._ms_loop += (time.perf_counter() - t_step) * 1e3
                if outcome is not None:
                    return outcome
                if self._steps >= cfg.max_steps:
                    return "timeout"
                if step + 1 >= CONTEXT:
                    if self._x_takeover is None:
                        self._x_takeover = float(ego.front[0])
                    nb, nb_ids = neighbours_of(ego.centre, world_state)
                    lane_offset, lane_heading = self.world.lane_frame(ego.state[None, :2])
                    obs = Observation(
                        rasters=np.stack(rasters)[None], states=np.stack(states)[None],
                        length=np.array([ego.length]), width=np.array([ego.width]),
                        lane_offset=lane_offset, lane_heading=lane_heading, neighbours=nb,
                        expert_action=ego_actions[i][None] if i < len(ego_actions) else None,
                        oracle_future=oracle_future(log, nb_ids, frame, horizon) if needs_oracle else None,
                    )
                    action = np.asarray((yield obs), dtype=np.float64)
                    if action.shape != (1, 2) or not np.all(np.isfinite(action)):
                        raise ValueError(f"controller {key.controller!r} returned a bad action {action!r} "
                                         f"(expected a finite array of shape (1, 2))")
                    action = action[0]
                frame += 1
                step += 1

    def _judge(self, ego: EgoVehicle, others: VehicleStates, session: SumoSession, controlled: bool):
        """Outcome of the step just simulated, or None to go on."""
        if not controlled:
            return None
        if any("ego" in pair for pair in session.collisions()):
            self._sumo_collisions += 1
        if len(others):
            # A cheap window first (no vehicle is longer than 30 m), then bounding circles: the exact
            # box test runs only on the few vehicles that could touch.
            d = others.centre - ego.centre
            near = np.flatnonzero((np.abs(d[:, 0]) < 0.5 * ego.length + 15.0) & (np.abs(d[:, 1]) < 5.0))
            if len(near):
                reach = 0.5 * (np.hypot(others.length[near], others.width[near])
                               + np.hypot(ego.length, ego.width))
                dn = d[near]
                near = near[dn[:, 0] * dn[:, 0] + dn[:, 1] * dn[:, 1] < reach * reach]
            if len(near):
                hit = collision.overlaps(ego.centre, ego.heading, ego.length, ego.width, others.centre[near],
                                         others.heading[near], others.length[near], others.width[near],
                                         tolerance=self.config.collision_tolerance)
                if hit.any():
                    j = near[np.flatnonzero(hit)[0]]
                    kind = collision.classify(ego.centre, ego.heading, ego.length, others.centre[j])
                    self._collision = (kind, others.ids[j])
                    return "collision"
        corners = collision.box_corners(ego.centre[None], ego.heading[None], ego.length, ego.width)[0]
        if not self.world.roadmap.contains(corners).all():
            return "off_road"
        if ego.front[0] >= self.config.success_x:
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
        kind, other = self._collision
        return EpisodeResult(
            slot=self.key.slot, vehicle_id=int(self.key.vehicle_id), controller=self.key.controller,
            traffic=self.key.traffic, seed=int(self.key.seed), start_frame=self.start_frame,
            checkpoint=self.key.checkpoint, predictor=self.key.predictor, code_version=code_version(),
            options=self.key.options, sumo=self.key.sumo,
            outcome=outcome, success=outcome == "success", collision=kind, collision_with=str(other),
            off_road=outcome == "off_road", steps=steps, time_s=round(steps * 0.1, 1),
            distance_m=float(final_x - x0) if x0 is not None and steps else 0.0,
            mean_speed=float(np.mean(self._speeds)) if steps else 0.0,
            cost_proximity=mean("proximity"), cost_lane=mean("lane"), cost_offroad=mean("offroad"),
            ms_per_step=(self._ms_loop + self._ms_ctrl) / max(steps, 1),
            ms_controller=self._ms_ctrl / max(steps, 1), sumo_collisions=self._sumo_collisions,
            final_x=final_x if np.isfinite(final_x) else 0.0, error=error,
        )

