"""DFM-KM MPC, the decoupled planner (paper, "DFM-KM").

The decoupled model's point: the environment is predicted once per step, for a fixed reference
trajectory of the ego (its zero-action rollout: keep speed and heading), and only the ego moves inside
that prediction, through the kinematic model and the shifted C^km masks.  So the planner needs no
learned model to be useful: any environment predictor that renders T future rasters will do
(ppuu.control.predictors: constant velocity, the log's oracle, a learned forward model).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from ppuu.bounds import bounded
from ppuu.control.base import Requirements
from ppuu.control.predictors import EnvironmentPredictor, make_predictor
from ppuu.mpc import DfmKmMpc, DfmKmMpcConfig
from ppuu.observation import Neighbours, Observation
from ppuu.raster import StaticMap


@dataclass
class PlannerTimings:
    """Accumulated wall time of the planner's two stages [ms] and the number of calls."""

    predict_ms: float = 0.0
    optimise_ms: float = 0.0
    calls: int = 0


@dataclass(frozen=True)
class PlanSchedule:
    """When the DFM-KM MPC controller predicts the environment and optimises the plan.

    The paper does both at every step ("take the first action ... only to re-plan again at the next
    time step", with the environment predicted afresh each time): the default.  The two opt-in
    settings trade that for speed, each agent on its own clock (`_Stagger`: the agents of a batch are
    spread over the k phases, so each step does ~1/k of the work rather than all of it every k-th step):

    * replan_every = k: an agent predicts and optimises every k-th step only and in between executes
      its last plan's next actions (open loop for k - 1 steps); for MPC-driven traffic;
    * predict_every = k: the plan is optimised every step, but the environment is predicted every k-th
      step only, T + k - 1 frames ahead; the steps in between optimise on that prediction shifted to
      the current step (frames and reference poses [a, a + T) at age a: the frames are centred on the
      reference poses they were predicted for, and C^km places the ego's KM pose relative to them);
      for a learned (slow) predictor.

    At most one of the two is > 1."""

    replan_every: int = bounded(1, 1, 100)
    """k >= 1: each agent re-plans every k-th step (1: every step, the paper)."""
    predict_every: int = bounded(1, 1, 100)
    """k >= 1: each agent's environment is re-predicted every k-th step (1: every step, the paper)."""

    def __post_init__(self):
        if self.replan_every < 1 or self.predict_every < 1:
            raise ValueError(f"PlanSchedule: replan_every and predict_every must be >= 1, got "
                             f"{self.replan_every}, {self.predict_every}")
        if self.replan_every > 1 and self.predict_every > 1:
            raise ValueError("PlanSchedule: at most one of replan_every and predict_every may be > 1")


@dataclass(frozen=True)
class TrafficSchedule(PlanSchedule):
    """The schedule of `dfm-km-mpc-fast` (MPC-driven traffic): re-plan every 5th step.  With ~150
    constant-velocity-predictor agents the batched plan of all of them costs ~1.7-2.5 s on one core
    (0.4-0.6 steps/s when every agent plans every step); planning a fifth of them per step cut the warm
    step 4.8-6.3x, to 1.9-2.4 steps/s measured (docs/performance.md, "MPC").  On the crash table's egos
    (replay traffic) re-planning every 4th or 5th step gave the every-step outcomes.  K is not part of
    the traffic name: change it only together with the name, or episodes recorded with it change."""

    replan_every: int = bounded(5, 1, 100)
    """k: each agent re-plans every 5th step (open loop for the 4 steps in between, 0.4 s)."""


class _Stagger:
    """Per-agent age of something refreshed every k calls (a plan, a prediction), the agents spread over
    the k phases.

    Each call, an agent with a fresh-enough value ages by one; the others (new agents, those reset, and
    those whose value has served k calls) are due.  A due agent that had a value keeps its phase (it is
    next due k calls later); a new one takes the phase with the fewest agents (on ties the latest, so a
    lone agent, the ego, keeps its first value for k calls), so a batch of agents that all arrive at once
    is due ~n/k at a time after its first call.  Everything is relative to each agent's own calls, so
    the result depends only on the sequence of observations."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.age: dict = {}
        """Agent id -> calls since its value was refreshed (0 on the call that refreshes it)."""
        self._left: dict = {}
        """Agent id -> further calls its current value serves."""

    def forget(self, ids) -> None:
        for i in ids:
            self.age.pop(i, None)
            self._left.pop(i, None)

    def due(self, ids: tuple) -> tuple[list[int], dict]:
        """Advance one call for the agents `ids` (agents absent are forgotten).  Returns the rows of the
        due agents and, for those that had a value, its age before this call (id -> age)."""
        alive = set(ids)
        self.forget([i for i in self.age if i not in alive])
        rows, old, counts = [], {}, [0] * self.k
        for r, i in enumerate(ids):
            if self._left.get(i, 0) > 0:
                self._left[i] -= 1
                self.age[i] += 1
                counts[self._left[i]] += 1
            else:
                rows.append(r)
                if i in self.age:
                    old[i] = self.age[i]
        for r in rows:
            i = ids[r]
            if i in old:
                left = self.k - 1
            else:
                left = max(range(self.k), key=lambda v: (-counts[v], v))
            self._left[i], self.age[i] = left, 0
            counts[left] += 1
        return rows, old


def take(obs: Observation, rows: list[int]) -> Observation:
    """The agents `rows` of `obs` (copies of their arrays, in that order)."""
    idx = np.asarray(rows, dtype=np.int64)

    def nb(n: Neighbours | None) -> Neighbours | None:
        fields = Neighbours.__dataclass_fields__
        return None if n is None else Neighbours(*(getattr(n, f)[idx] for f in fields))

    ids = obs.agent_ids()
    return Observation(
        rasters=obs.rasters[idx], states=obs.states[idx], length=np.asarray(obs.length)[idx],
        width=np.asarray(obs.width)[idx], lane_offset=np.asarray(obs.lane_offset)[idx],
        lane_heading=np.asarray(obs.lane_heading)[idx], neighbours=nb(obs.neighbours),
        expert_action=None if obs.expert_action is None else obs.expert_action[idx],
        oracle_future=nb(obs.oracle_future), ids=tuple(ids[r] for r in rows),
    )


class DfmKmMpcController:
    """DFM-KM MPC (paper): predict T environment frames once, then N gradient steps on the plan through
    the kinematic model and C^km; execute the first action.  Batched over the n agents of `obs`.

    Per-agent state: each agent's last plan (T, 2), keyed by its id (`obs.ids`), the warm start of its
    next step (`DfmKmMpcConfig.warm_start`); an agent without one (new, or `reset`) starts from zero
    actions, exactly as a batch of new agents does.  Plans of agents that left are dropped at each act.
    With a non-default `PlanSchedule`, also each agent's plan or prediction and its age."""

    name = "dfm-km-mpc"

    def __init__(self, predictor: EnvironmentPredictor, config: DfmKmMpcConfig | None = None,
                 schedule: PlanSchedule | None = None) -> None:
        self.predictor = predictor
        self.config = config or DfmKmMpcConfig()
        self.schedule = schedule or PlanSchedule()
        if self.schedule.replan_every > self.config.horizon:
            raise ValueError(f"PlanSchedule.replan_every {self.schedule.replan_every} exceeds the "
                             f"horizon {self.config.horizon}: the plan would run out")
        self.mpc = DfmKmMpc(self.config)
        self.horizon = self.config.horizon
        self.requirements = Requirements(horizon=self.horizon, needs_oracle=predictor.needs_oracle)
        self.timings = PlannerTimings()
        self._plans: dict = {}
        """Agent id -> its last plan (T, 2) float32 [physical actions]."""
        k = max(self.schedule.replan_every, self.schedule.predict_every)
        self._stagger = _Stagger(k)
        self._predictions: dict = {}
        """predict_every > 1: agent id -> (reference (T + k - 1, 5), frames (T + k - 1, C, rows, cols))."""

    def reset(self, ids=()) -> None:
        """Forget the plans of agents `ids` (an int n, as older callers pass: agents 0..n-1)."""
        if isinstance(ids, int):
            ids = range(ids)
        ids = tuple(ids)
        for i in ids:
            self._plans.pop(i, None)
            self._predictions.pop(i, None)
        self._stagger.forget(ids)

    def _prev_plan(self, ids: tuple) -> torch.Tensor | None:
        if not self.config.warm_start or not any(i in self._plans for i in ids):
            return None
        zero = torch.zeros(self.horizon, 2)
        return torch.stack([self._plans.get(i, zero) for i in ids])

    def act(self, obs: Observation) -> np.ndarray:
        if self.schedule.replan_every > 1:
            return self._act_replan(obs)
        if self.schedule.predict_every > 1:
            return self._act_repredict(obs)
        ids = obs.agent_ids()
        t0 = time.perf_counter()
        ref, frames = self.predictor.predict(obs, self.horizon)
        t1 = time.perf_counter()
        res = self._optimise(obs, ref, frames, self._prev_plan(ids))
        return self._finish(res, ids, t0, t1)

    def _finish(self, res, ids: tuple, t0: float, t1: float) -> np.ndarray:
        """Keep the agents' plans (warm starts), count the time of prediction (t0 -> t1) and optimisation
        (t1 -> now); -> the first actions (n, 2) float64."""
        t2 = time.perf_counter()
        if self.config.warm_start:
            self._plans = {i: res.actions[r].to(torch.float32) for r, i in enumerate(ids)}
        self.timings.predict_ms += (t1 - t0) * 1e3
        self.timings.optimise_ms += (t2 - t1) * 1e3
        self.timings.calls += 1
        return res.first.to(torch.float64).numpy()

    def _optimise(self, obs: Observation, ref: torch.Tensor, frames: torch.Tensor,
                  prev: torch.Tensor | None):
        state = torch.from_numpy(np.asarray(obs.state, dtype=np.float32))
        return self.mpc.plan(state, ref.to(torch.float32), frames, torch.from_numpy(obs.length).float(),
                             torch.from_numpy(obs.width).float(), prev_plan=prev)

    def _act_replan(self, obs: Observation) -> np.ndarray:
        """replan_every = k: the due agents predict and plan; every agent executes its plan's action at
        its age."""
        ids = obs.agent_ids()
        self._plans = {i: self._plans[i] for i in ids if i in self._plans}
        rows, old = self._stagger.due(ids)
        t0 = t1 = t2 = time.perf_counter()
        if rows:
            sub = obs if len(rows) == len(ids) else take(obs, rows)
            prev = None
            if self.config.warm_start and old:
                # initial_plan shifts by one step: hand it the old plan from the action last executed.
                zero = torch.zeros(self.horizon, 2)
                prev = torch.stack([
                    torch.cat([self._plans[i][old[i]:], zero[: old[i]]]) if i in old else zero
                    for i in (ids[r] for r in rows)
                ])
            ref, frames = self.predictor.predict(sub, self.horizon)
            t1 = time.perf_counter()
            res = self._optimise(sub, ref, frames, prev)
            t2 = time.perf_counter()
            for r, row in enumerate(rows):
                self._plans[ids[row]] = res.actions[r].to(torch.float32)
        self.timings.predict_ms += (t1 - t0) * 1e3
        self.timings.optimise_ms += (t2 - t1) * 1e3
        self.timings.calls += 1
        age = self._stagger.age
        return np.stack([self._plans[i][age[i]].to(torch.float64).numpy() for i in ids])

    def _act_repredict(self, obs: Observation) -> np.ndarray:
        """predict_every = k: the due agents predict T + k - 1 frames; every agent plans on its prediction
        from its age on."""
        ids = obs.agent_ids()
        self._predictions = {i: self._predictions[i] for i in ids if i in self._predictions}
        rows, _ = self._stagger.due(ids)
        t0 = time.perf_counter()
        if rows:
            sub = obs if len(rows) == len(ids) else take(obs, rows)
            ref, frames = self.predictor.predict(sub, self.horizon + self._stagger.k - 1)
            for r, row in enumerate(rows):
                self._predictions[ids[row]] = (ref[r], frames[r])
        t1 = time.perf_counter()
        T, age = self.horizon, self._stagger.age
        if len(ids) == 1:  # the ego: views, no copies
            (ref_p, frames_p), a = self._predictions[ids[0]], age[ids[0]]
            ref, frames = ref_p[None, a: a + T], frames_p[None, a: a + T]
        else:
            ref = torch.stack([self._predictions[i][0][age[i]: age[i] + T] for i in ids])
            frames = torch.stack([self._predictions[i][1][age[i]: age[i] + T] for i in ids])
        res = self._optimise(obs, ref, frames, self._prev_plan(ids))
        return self._finish(res, ids, t0, t1)


def make_dfm_km_mpc(static_map: StaticMap, predictor: str = "constant-velocity",
                    config: DfmKmMpcConfig | None = None,
                    schedule: PlanSchedule = PlanSchedule()) -> DfmKmMpcController:
    """`dfm-km-mpc`: options are the fields of DfmKmMpcConfig, its KmCostConfig and PlanSchedule
    (`--options predict_every=4`); `predictor`: one of ppuu.control.predictors.PREDICTORS."""
    return DfmKmMpcController(make_predictor(predictor, static_map), config, schedule)


def make_dfm_km_mpc_fast(static_map: StaticMap, predictor: str = "constant-velocity",
                         config: DfmKmMpcConfig | None = None,
                         schedule: TrafficSchedule = TrafficSchedule()) -> DfmKmMpcController:
    """`dfm-km-mpc-fast`: DFM-KM MPC with `TrafficSchedule` (each agent re-plans every 5th step), the
    setting for MPC-driven traffic (`--traffic dfm-km-mpc-fast`); `--options replan_every=K` changes K."""
    ctl = make_dfm_km_mpc(static_map, predictor, config, schedule)
    ctl.name = "dfm-km-mpc-fast"
    return ctl
