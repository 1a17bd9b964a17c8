"""CFM-KM MPC (paper, appendix "CFM-KM MPC" and its pseudocode).

**CFM-KM MPC.**  Per control step, for each agent, with its 20-frame context and ego state s_0:

    z <- z0 (the z-scored physical zero action, as the reference planners start)
    N = 11 times:   s_1..s_T   = KM rollout of s_0 under a = mean + std * z          (T = 20 frames, 2 s)
                    I_1..I_T   = CFM-KM unroll from the context, conditioned on s_1..s_T (with gradients)
                    J = sum_t gamma^(t+1)/T [C_prox + 0.32 C_lane + 0.32 C_offroad](I_t, s_t)
                    z <- z - lr * clip(dJ/dz),   lr = 0.31, clip: inf-norm 1 per agent (the reference's)
    return a_1 = mean + std * clamp(z_1, -3, 3)

C is the PPUU cost (ppuu.costs.ppuu_cost) read off the predicted frames around the KM pose (the frames are
centred on s_t), the speed that sizes the proximity mask detached: the paper's "C" of the CFM methods,
not C^km; gradients reach the actions through the forward model and the KM states it is conditioned on.
The uncertainty term is not used (paper: it made each iteration impractically slow).  Plain gradient
descent as the pseudocode; the actions are z-scored with the DFM-KM MPC's scale (std 1 m/s^2, 0.05
rad/s: `CfmKmMpcConfig.action_std`), the policies' too.  The forward model runs in eval mode with
z = 0.  Agents are independent (no batch-coupled layers), so a batch of agents is planned in one
unroll per iteration.

Cost: every iteration re-runs the forward model over the horizon forward and backward - the reason this
planner is ~20-50x slower per step than DFM-KM MPC, which predicts the frames once (scripts/table2.py).

The zero-action forward-model predictor that times DFM-KM MPC with the same forward model
(scripts/table2.py) is ppuu.control.predictors.ZeroActionPredictor.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ppuu import kinematics
from ppuu.bounds import bounded
from ppuu.control.base import Requirements
from ppuu.control.policy import resolve_fm
from ppuu.costs import ppuu_cost
from ppuu.models import ForwardModel, load_forward_model
from ppuu.observation import Observation
from ppuu.units import ACTION_MEAN, ACTION_STD

DEFAULT_FM = "cfm-km-cpu"
"""The shipped forward model CFM-KM MPC uses without a checkpoint."""


@dataclass(frozen=True)
class CfmKmMpcConfig:
    """Hyper-parameters of CFM-KM MPC (paper appendix: found by random search)."""

    horizon: int = bounded(20, 1, 200)
    """Plan length T [frames of 0.1 s] (paper: 20, 2 s; options: 1..200)."""
    iterations: int = bounded(11, 0, 1000)
    """Gradient-descent iterations N per control step (paper: 11)."""
    lr: float = bounded(0.31, 0.0, 100.0, lo_open=True)
    """Learning rate of the plain gradient step, in z-scored action units (paper: 0.31)."""
    proximity_weight: float = bounded(1.0, 0.0)
    """Weight of C_proximity (paper: 1); the weights are >= 0."""
    lane_weight: float = bounded(0.32, 0.0)
    """Weight of C_lane (paper: 0.32)."""
    offroad_weight: float = bounded(0.32, 0.0)
    """Weight of C_offroad (paper: 0.32)."""
    gamma: float = bounded(0.99, 0.0, 1.0, lo_open=True)
    """Per-step discount: step t (0-based) weighted gamma^(t+1)."""
    grad_clip: float = bounded(1.0, 0.0, None, lo_open=True)
    """Inf-norm clip of each agent's gradient per iteration (reference: 1); inf disables."""
    action_clip: float = bounded(3.0, 0.0, 100.0, lo_open=True)
    """The executed action is clamped to mean +- action_clip * std."""
    action_mean: tuple[float, float] = ACTION_MEAN
    """Mean of (a0 [m/s^2], a1 [rad/s]) of the z-scoring of the plan."""
    action_std: tuple[float, float] = ACTION_STD
    """Std of the same: the DFM-KM MPC's scale (ppuu.mpc; chosen, not fitted: the learning data's
    0.33 m/s^2 and 0.012 rad/s would cap the plan at 1 m/s^2 under the +-3 std clamp), so both planners
    and the policies share one action range and one meaning of the learning rate."""

    def __post_init__(self):
        if len(self.action_mean) != 2 or len(self.action_std) != 2 or min(self.action_std) <= 0:
            raise ValueError(f"CfmKmMpcConfig.action_mean/std: two values each, std > 0, got "
                             f"{self.action_mean}, {self.action_std}")
        if self.horizon < 1 or self.iterations < 0:
            raise ValueError(f"CfmKmMpcConfig: horizon >= 1 and iterations >= 0, got {self.horizon}, "
                             f"{self.iterations}")
        if not self.lr > 0 or not self.grad_clip > 0 or not self.action_clip > 0 or not 0 < self.gamma <= 1:
            raise ValueError("CfmKmMpcConfig: lr, grad_clip, action_clip > 0 and gamma in (0, 1]")


@dataclass(frozen=True)
class CoupledPlan:
    """One CFM-KM MPC planning step for B agents."""

    actions: torch.Tensor
    """(B, T, 2) the plan, physical (a0 [m/s^2], a1 [rad/s]), clamped to +-action_clip std."""
    first: torch.Tensor
    """(B, 2) the action to execute now."""
    cost: torch.Tensor
    """(B,) J of the plan at the last iteration's evaluation (before its step)."""
    costs: list
    """J summed over the agents at each iteration (the descent's trace), floats."""


class CfmKmMpc:
    """The CFM-KM MPC optimiser around one CFM-KM forward model (module docstring)."""

    def __init__(self, fm: ForwardModel, config: CfmKmMpcConfig | None = None):
        if fm.config.variant != "cfm-km":
            raise ValueError(f"CFM-KM MPC needs a cfm-km forward model, got {fm.config.variant}")
        self.fm = fm.eval()
        for p in self.fm.parameters():
            p.requires_grad_(False)
        self.config = config or CfmKmMpcConfig()

    def denormalise(self, z: torch.Tensor) -> torch.Tensor:
        """(..., 2) z-scored plan -> physical actions."""
        c = self.config
        return z * torch.tensor(c.action_std, dtype=z.dtype) + torch.tensor(c.action_mean, dtype=z.dtype)

    def objective(self, z: torch.Tensor, context_images: torch.Tensor, context_states: torch.Tensor,
                  lengths: torch.Tensor, widths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """J (B,) of z-scored plans z (B, T, 2) and the KM states (B, T, 5); differentiable w.r.t. z."""
        c = self.config
        fm = self.fm
        actions = self.denormalise(z)
        km = kinematics.rollout(context_states[:, -1], actions)
        r = fm.unroll(context_images, context_states, km_states=km)
        T = z.shape[1]
        cost = ppuu_cost(r.images, lengths[:, None], widths[:, None], km[..., 4].detach())
        per = c.proximity_weight * cost["proximity"] + c.lane_weight * cost["lane"] + \
            c.offroad_weight * cost["offroad"]
        t = torch.arange(1, T + 1, dtype=per.dtype, device=per.device)
        disc = torch.as_tensor(c.gamma, dtype=per.dtype).pow(t) / T
        return (per * disc).sum(1), km

    def plan(self, context_images: torch.Tensor, context_states: torch.Tensor, lengths: torch.Tensor,
             widths: torch.Tensor) -> CoupledPlan:
        """Plan for B agents: context_images (B, 20, 3, 117, 24) in [0, 1], context_states (B, 20, 5) raw,
        lengths, widths (B,) [m]."""
        c = self.config
        b = context_images.shape[0]
        zero = torch.zeros(b, c.horizon, 2, dtype=context_states.dtype, device=context_states.device)
        mean = torch.tensor(c.action_mean, dtype=zero.dtype)
        z = (zero - mean) / torch.tensor(c.action_std, dtype=zero.dtype)
        trace = []
        J = torch.zeros(b)
        with torch.enable_grad():
            for _ in range(c.iterations):
                z = z.detach().requires_grad_(True)
                J, _ = self.objective(z, context_images, context_states, lengths, widths)
                (g,) = torch.autograd.grad(J.sum(), z)
                trace.append(float(J.detach().sum()))
                if not math.isinf(c.grad_clip):
                    norm = g.abs().amax(dim=(1, 2), keepdim=True)
                    g = g * (c.grad_clip / (norm + 1e-6)).clamp_max(1.0)
                z = z.detach() - c.lr * g
        z = z.detach().clamp(-c.action_clip, c.action_clip)
        actions = self.denormalise(z)
        return CoupledPlan(actions, actions[:, 0], J.detach(), trace)


class CfmKmMpcController:
    """`cfm-km-mpc`: CFM-KM MPC for the n agents of an observation (one batched plan per step)."""

    name = "cfm-km-mpc"
    requirements = Requirements()
    """It plans on its own forward model's frames: nothing beyond rasters and states."""

    def __init__(self, checkpoint: str | os.PathLike = "", config: CfmKmMpcConfig = CfmKmMpcConfig()) -> None:
        self.checkpoint = resolve_fm(checkpoint or DEFAULT_FM)
        self.mpc = CfmKmMpc(load_forward_model(self.checkpoint), config)
        self.config = config
        self.plan_ms = 0.0
        """Accumulated planning wall time [ms]."""
        self.calls = 0

    def reset(self, ids=()) -> None:
        pass  # re-initialised every step (the paper's a <- 0): no per-agent state

    def act(self, obs: Observation) -> np.ndarray:
        t0 = time.perf_counter()
        imgs = torch.from_numpy(np.ascontiguousarray(obs.rasters[:, :, :3])).to(torch.float32) / 255.0
        states = torch.from_numpy(np.asarray(obs.states, dtype=np.float32))
        res = self.mpc.plan(imgs, states, torch.from_numpy(np.asarray(obs.length, dtype=np.float32)),
                            torch.from_numpy(np.asarray(obs.width, dtype=np.float32)))
        self.plan_ms += (time.perf_counter() - t0) * 1e3
        self.calls += 1
        return res.first.to(torch.float64).numpy()


def make_cfm_km_mpc(checkpoint: str = "", config: CfmKmMpcConfig = CfmKmMpcConfig()) -> CfmKmMpcController:
    return CfmKmMpcController(checkpoint, config)


def default_checkpoint() -> Path:
    """The forward model `cfm-km-mpc` loads without a checkpoint (the shipped DEFAULT_FM)."""
    return resolve_fm(DEFAULT_FM)

