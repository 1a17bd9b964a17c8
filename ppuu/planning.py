"""The decoupled planner: environment predictors and the DFM-KM MPC controller.

The decoupled model's point (paper, "DFM-KM"): the environment is predicted once per step, for a fixed
reference trajectory of the ego (its zero-action rollout: keep speed and heading), and only the ego moves
inside that prediction, through the kinematic model and the shifted C^km masks.  So the planner needs
no learned model to be useful: any environment predictor that renders T future rasters will do.

* `ConstantVelocityPredictor`: the other vehicles keep their speed and heading (no learning);
* `OraclePredictor`: the log's own future of the other vehicles (replay traffic only): an upper bound,
  labelled "oracle" wherever it appears;
* the learned forward model (zero-action unrolls, as the paper does) plugs into the same interface.

Each renders with the same rasteriser as the observations (ppuu.raster), centred on the reference poses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from ppuu import kinematics
from ppuu.controllers import register
from ppuu.mpc import DfmKmMpc, DfmKmMpcConfig
from ppuu.observation import Neighbours, Observation
from ppuu.raster import StaticMap, render_static, render_vehicles


class EnvironmentPredictor(Protocol):
    label: str
    needs_oracle: bool

    def predict(self, obs: Observation, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (reference states (n, T, 5), frames (n, T, 3, 117, 24) float in [0, 1]): frame t is the
        environment after t+1 steps, centred on reference state t."""


def reference_trajectory(state: torch.Tensor, horizon: int) -> torch.Tensor:
    """(n, T, 5) zero-action rollout of (n, 5) states: the poses the predicted frames are centred on."""
    zeros = torch.zeros(state.shape[0], horizon, 2, dtype=state.dtype)
    return kinematics.rollout(state, zeros)


def render_future(static_map: StaticMap, ref: torch.Tensor, lengths: torch.Tensor, boxes: torch.Tensor,
                  valid: torch.Tensor) -> torch.Tensor:
    """Frames (n, T, 3, rows, cols) of vehicles `boxes` (n, T, m, 6) [valid (n, T, m)] seen from the
    reference poses ref (n, T, 5) of egos of length `lengths` (n,) [m]."""
    n, T = ref.shape[:2]
    heading = ref[..., 2:4]
    centre = ref[..., :2] + 0.5 * lengths[:, None, None] * heading
    c = centre.reshape(n * T, 2).to(torch.float32)
    h = heading.reshape(n * T, 2).to(torch.float32)
    static = render_static(static_map, c, h)  # (nT, 2, rows, cols)
    cars = render_vehicles(c, h, boxes.reshape(n * T, -1, 6).to(torch.float32), valid.reshape(n * T, -1))
    frames = torch.stack([static[:, 0], cars, static[:, 1]], dim=1)
    return frames.view(n, T, 3, *frames.shape[-2:])


def _boxes(centre: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> torch.Tensor:
    arr = np.concatenate([centre, heading, length[..., None], width[..., None]], axis=-1)
    return torch.from_numpy(arr.astype(np.float32))


class ConstantVelocityPredictor:
    """Other vehicles keep their current speed and heading."""

    label = "constant-velocity"
    needs_oracle = False

    def __init__(self, static_map: StaticMap, dt: float = kinematics.DT) -> None:
        self.static_map = static_map
        self.dt = dt

    def predict(self, obs: Observation, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        state = torch.from_numpy(np.asarray(obs.state, dtype=np.float64))
        ref = reference_trajectory(state, horizon)
        nb: Neighbours = obs.neighbours
        k = np.arange(1, horizon + 1, dtype=np.float64)[None, :, None, None] * self.dt
        centre = nb.centre[:, None] + (nb.speed[..., None] * nb.heading)[:, None] * k  # (n, T, m, 2)
        rep = lambda a: np.broadcast_to(a[:, None], (a.shape[0], horizon) + a.shape[1:])  # noqa: E731
        boxes = _boxes(centre, rep(nb.heading), rep(nb.length), rep(nb.width))
        valid = torch.from_numpy(np.array(rep(nb.valid)))
        return ref, render_future(self.static_map, ref, torch.from_numpy(obs.length), boxes, valid)


class OraclePredictor:
    """The log's future of the other vehicles (replay traffic only): an upper bound, not a method."""

    label = "oracle"
    needs_oracle = True

    def __init__(self, static_map: StaticMap) -> None:
        self.static_map = static_map

    def predict(self, obs: Observation, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        fut = obs.oracle_future
        if fut is None:
            raise ValueError("the oracle predictor needs obs.oracle_future (replay traffic only)")
        if fut.centre.shape[1] < horizon:
            raise ValueError(f"oracle future covers {fut.centre.shape[1]} steps, the plan needs {horizon}")
        state = torch.from_numpy(np.asarray(obs.state, dtype=np.float64))
        ref = reference_trajectory(state, horizon)
        sl = slice(0, horizon)
        boxes = _boxes(fut.centre[:, sl], fut.heading[:, sl], fut.length[:, sl], fut.width[:, sl])
        valid = torch.from_numpy(np.ascontiguousarray(fut.valid[:, sl]))
        return ref, render_future(self.static_map, ref, torch.from_numpy(obs.length), boxes, valid)


@dataclass
class PlannerTimings:
    """Accumulated wall time of the planner's two stages [ms] and the number of calls."""

    predict_ms: float = 0.0
    optimise_ms: float = 0.0
    calls: int = 0


class DfmKmMpcController:
    """DFM-KM MPC (paper): predict T environment frames once, then N gradient steps on the plan through
    the kinematic model and C^km; execute the first action.  Batched over the n agents of `obs`.

    Per-agent state: each agent's last plan (T, 2), keyed by its id (`obs.ids`), the warm start of its
    next step (`DfmKmMpcConfig.warm_start`); an agent without one (new, or `reset`) starts from zero
    actions, exactly as a batch of new agents does.  Plans of agents that left are dropped at each act."""

    name = "dfm-km-mpc"

    def __init__(self, predictor: EnvironmentPredictor, config: DfmKmMpcConfig | None = None) -> None:
        self.predictor = predictor
        self.config = config or DfmKmMpcConfig()
        self.mpc = DfmKmMpc(self.config)
        self.horizon = self.config.horizon
        self.needs_oracle = predictor.needs_oracle
        self.timings = PlannerTimings()
        self._plans: dict = {}
        """Agent id -> its last plan (T, 2) float32 [physical actions]."""

    def reset(self, ids=()) -> None:
        """Forget the plans of agents `ids` (an int n, as older callers pass: agents 0..n-1)."""
        if isinstance(ids, int):
            ids = range(ids)
        for i in ids:
            self._plans.pop(i, None)

    def _prev_plan(self, ids: tuple) -> torch.Tensor | None:
        if not self.config.warm_start or not any(i in self._plans for i in ids):
            return None
        zero = torch.zeros(self.horizon, 2)
        return torch.stack([self._plans.get(i, zero) for i in ids])

    def act(self, obs: Observation) -> np.ndarray:
        ids = obs.agent_ids()
        t0 = time.perf_counter()
        ref, frames = self.predictor.predict(obs, self.horizon)
        t1 = time.perf_counter()
        state = torch.from_numpy(np.asarray(obs.state, dtype=np.float32))
        res = self.mpc.plan(state, ref.to(torch.float32), frames, torch.from_numpy(obs.length).float(),
                            torch.from_numpy(obs.width).float(), prev_plan=self._prev_plan(ids))
        t2 = time.perf_counter()
        if self.config.warm_start:
            self._plans = {i: res.actions[r].to(torch.float32) for r, i in enumerate(ids)}
        self.timings.predict_ms += (t1 - t0) * 1e3
        self.timings.optimise_ms += (t2 - t1) * 1e3
        self.timings.calls += 1
        return res.first.to(torch.float64).numpy()


PREDICTORS = ("constant-velocity", "oracle", "dfm-km@CHECKPOINT", "dfm-km+map@CHECKPOINT")
"""Environment predictors of `make_dfm_km_mpc`; CHECKPOINT: a forward-model checkpoint path or the name of a
shipped one (ppuu.models.predictor)."""


def make_dfm_km_mpc(static_map: StaticMap, predictor: str = "constant-velocity",
                    config: DfmKmMpcConfig | None = None) -> DfmKmMpcController:
    predictors = {"constant-velocity": ConstantVelocityPredictor, "oracle": OraclePredictor}
    if predictor.startswith(("dfm-km@", "dfm-km+map@")):
        # The learned DFM-KM forward model (ppuu.models.predictor): dfm-km@PATH or dfm-km@SHIPPED_NAME.
        from ppuu.models.predictor import learned_predictor

        return DfmKmMpcController(learned_predictor(predictor, static_map), config)
    if predictor not in predictors:
        raise ValueError(f"unknown predictor {predictor!r}; available: {', '.join(predictors)}, "
                         f"dfm-km@CHECKPOINT, dfm-km+map@CHECKPOINT")
    return DfmKmMpcController(predictors[predictor](static_map), config)


register("dfm-km-mpc", make_dfm_km_mpc)
