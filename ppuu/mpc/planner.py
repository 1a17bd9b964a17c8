"""The DFM-KM MPC planner (`DfmKmMpc`): the descent of `ppuu.mpc` on the z-scored plan, with the sparse
backend (`ppuu.mpc.sparse.SparseKmObjective`, the default) or the autograd reference (`kinematics.rollout`
and `costs.km_cost` differentiated by torch, ~10x slower)."""

from __future__ import annotations

import math

import torch

from ppuu import kinematics
from ppuu.costs import check_frames, km_cost
from ppuu.mpc.config import DfmKmMpcConfig, PlanResult
from ppuu.mpc.sparse import SparseKmObjective, _Workspace


class DfmKmMpc:
    """Batched DFM-KM MPC: gradient descent on the action plan through the KM and C^km."""

    def __init__(self, config: DfmKmMpcConfig | None = None):
        self.config = config or DfmKmMpcConfig()
        self._workspace = _Workspace()

    def _stats(self, dtype, device):
        mean = torch.tensor(self.config.action_mean, dtype=dtype, device=device)
        std = torch.tensor(self.config.action_std, dtype=dtype, device=device)
        return mean, std

    def normalise(self, actions: torch.Tensor) -> torch.Tensor:
        """Physical actions (..., 2) -> z-scored."""
        mean, std = self._stats(actions.dtype, actions.device)
        return (actions - mean) / std

    def denormalise(self, z: torch.Tensor) -> torch.Tensor:
        """z-scored actions (..., 2) -> physical [m/s^2, rad/s]."""
        mean, std = self._stats(z.dtype, z.device)
        return mean + std * z

    def _check(self, ego_states, ref_states, frames, lengths, widths, prev_plan):
        cfg = self.config
        if ego_states.dim() != 2 or ego_states.shape[-1] != 5:
            raise ValueError(f"ego_states: expected (B, 5), got {tuple(ego_states.shape)}")
        B = ego_states.shape[0]
        if ref_states.shape != (B, cfg.horizon, 5):
            raise ValueError(
                f"ref_states: expected (B={B}, T={cfg.horizon}, 5), got {tuple(ref_states.shape)}"
            )
        check_frames(frames, cfg.cost.raster, (B, cfg.horizon))
        for name, t in (("lengths", lengths), ("widths", widths)):
            if t.shape != (B,):
                raise ValueError(f"{name}: expected ({B},), got {tuple(t.shape)}")
            if not bool((t > 0).all()):
                raise ValueError(f"{name}: must be > 0 [m]")
        if prev_plan is not None and prev_plan.shape != (B, cfg.horizon, 2):
            raise ValueError(f"prev_plan: expected (B={B}, T={cfg.horizon}, 2), got {tuple(prev_plan.shape)}")
        if ego_states.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"ego_states: expected float32 or float64, got {ego_states.dtype}")
        if not bool(torch.isfinite(ego_states).all()) or not bool(torch.isfinite(ref_states).all()):
            raise ValueError("ego_states/ref_states: non-finite values")
        lo, hi = torch.aminmax(frames)
        if not (bool(lo >= 0) and bool(hi <= 1)):  # also catches NaN
            raise ValueError(f"frames: values must lie in [0, 1], got [{float(lo)}, {float(hi)}]")

    def initial_plan(self, ego_states: torch.Tensor, prev_plan: torch.Tensor | None = None) -> torch.Tensor:
        """Starting z (B, T, 2): physical zero action, or the shifted previous plan (warm start)."""
        cfg = self.config
        dtype, dev = ego_states.dtype, ego_states.device
        zero = self.normalise(torch.zeros(2, dtype=dtype, device=dev))
        z = zero.expand(ego_states.shape[0], cfg.horizon, 2).clone()
        if cfg.warm_start and prev_plan is not None:
            z[:, :-1] = self.normalise(prev_plan.to(dtype)[:, 1:])
        return z

    def plan(
        self,
        ego_states: torch.Tensor,
        ref_states: torch.Tensor,
        frames: torch.Tensor,
        lengths: torch.Tensor,
        widths: torch.Tensor,
        prev_plan: torch.Tensor | None = None,
    ) -> PlanResult:
        """Optimise the plans of B egos.

        ego_states (B, 5) current KM states [world frame]; ref_states (B, T, 5) the poses the frames
        are centred on (the reference trajectory of the environment prediction); frames
        (B, T, 3|4, rows, cols) float in [0, 1], frame t the environment after action t; lengths,
        widths (B,) [m]; prev_plan (B, T, 2) physical, the previous step's `PlanResult.actions`
        (used only with warm_start).  The computation runs in ego_states' dtype.
        """
        self._check(ego_states, ref_states, frames, lengths, widths, prev_plan)
        device = ego_states.device
        if self.config.backend == "sparse" and device.type != "cpu":  # the sparse path is CPU code
            ego_states, ref_states, frames, lengths, widths = (
                t.cpu() for t in (ego_states, ref_states, frames, lengths, widths)
            )
            prev_plan = None if prev_plan is None else prev_plan.cpu()
        with torch.no_grad():
            if self.config.min_pixel > 0:
                frames = torch.where(frames > self.config.min_pixel, frames, 0.0)
            z0 = self.initial_plan(ego_states, prev_plan)
            if self.config.backend == "autograd":
                z, terms = self._optimise_autograd(ego_states, ref_states, frames, lengths, widths, z0)
            else:
                z, terms = self._optimise_sparse(ego_states, ref_states, frames, lengths, widths, z0)
            actions = self.denormalise(z.to(ego_states.dtype))
            states = kinematics.rollout(ego_states, actions, self.config.dt)
        actions, states = actions.to(device), states.to(device)
        terms = {k: v.to(device) for k, v in terms.items()}
        return PlanResult(
            actions=actions, first=actions[:, 0], cost=terms["total"], terms=terms, states=states
        )

    # -- sparse backend -------------------------------------------------------------------------

    def _optimise_sparse(self, ego_states, ref_states, frames, lengths, widths, z0):
        cfg = self.config
        mean, std = self._stats(ego_states.dtype, ego_states.device)
        zs, terms = [], []
        B, n = ego_states.shape[0], cfg.chunk_egos
        for sl in (slice(i, min(i + n, B)) for i in range(0, B, n)):
            obj = SparseKmObjective(
                ego_states[sl],
                ref_states[sl],
                frames[sl],
                lengths[sl],
                widths[sl],
                cfg.cost,
                mean,
                std,
                cfg.dt,
                workspace=self._workspace,
            )
            z = obj.optimise(z0[sl].transpose(1, 2), cfg.iterations, cfg.lr, cfg.grad_clip)
            z = z.clamp(-cfg.action_clip, cfg.action_clip)
            zs.append(z.transpose(1, 2))
            terms.append(obj.terms(z))
        keys = terms[0].keys()
        return torch.cat(zs), {k: torch.cat([t[k] for t in terms]) for k in keys}

    # -- autograd backend (reference) -----------------------------------------------------------

    def objective_autograd(self, z, ego_states, ref_states, frames, lengths, widths):
        """C^km terms and dJ/dz (B, T, 2) at z (B, T, 2) via kinematics.rollout, km_cost, autograd."""
        with torch.enable_grad():
            z = z.detach().requires_grad_(True)
            states = kinematics.rollout(ego_states, self.denormalise(z), self.config.dt)
            terms = km_cost(states, ref_states, frames, lengths, widths, z, self.config.cost)
            (g,) = torch.autograd.grad(terms["total"].sum(), z)
        return {k: v.detach() for k, v in terms.items()}, g

    def _optimise_autograd(self, ego_states, ref_states, frames, lengths, widths, z):
        cfg = self.config
        for _ in range(cfg.iterations):
            _, g = self.objective_autograd(z, ego_states, ref_states, frames, lengths, widths)
            z = z - cfg.lr * _clip(g, cfg.grad_clip, dims=(1, 2))
        z = z.clamp(-cfg.action_clip, cfg.action_clip)
        terms, _ = self.objective_autograd(z, ego_states, ref_states, frames, lengths, widths)
        return z, terms


def _clip(g: torch.Tensor, limit: float, dims: tuple[int, ...]) -> torch.Tensor:
    """Scale g so that its max |.| over dims is <= limit (torch's inf-norm clip_grad_norm_)."""
    if math.isinf(limit):
        return g
    norm = g.abs().amax(dim=dims, keepdim=True)
    return g * (limit / (norm + 1e-6)).clamp_max(1.0)
