"""The DFM-KM MPC's hyper-parameters (`DfmKmMpcConfig`) and the result of one planning step (`PlanResult`).

*Action normalisation.*  The optimisation runs on z-scored actions z = (a - mean) / std, as the
reference implementation does, so that one learning rate and one clip serve an acceleration of
~1 m/s^2 and a turning strength of ~0.05 rad/s alike; the jerk term is measured in z too.  The
defaults (mean 0, std 1.0 m/s^2 and 0.05 rad/s) are chosen, not fitted: the recorded SUMO slots give
0.46 m/s^2 and 0.012 rad/s (SUMO drives far more smoothly than NGSIM's drivers), and with those the
+-3 std clamp would forbid the swerve the stress test needs.  Statistics of a real dataset belong
here once a model is trained on one.  The returned plan is clamped to +-3 std (PPUU's policies and
bprop planner clamp the same way), which bounds it to +-3 m/s^2 and +-0.15 rad/s with the
defaults; the inner optimisation is unbounded.
Gradient descent is the paper's plain step (the reference fork defaults to Adam); the clip is the
reference's inf-norm clip at 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ppuu import kinematics
from ppuu.bounds import bounded
from ppuu.costs import KmCostConfig
from ppuu.units import ACTION_MEAN, ACTION_STD


@dataclass(frozen=True)
class DfmKmMpcConfig:
    """Hyper-parameters of the DFM-KM MPC (paper appendix) and of its implementation."""

    horizon: int = bounded(30, 2, 200)
    """Planning horizon T [steps of dt]; the frames must cover it (options: 2..200, 20 s)."""
    iterations: int = bounded(27, 0, 1000)
    """Gradient-descent iterations N per planning step."""
    lr: float = bounded(0.48, 0.0, 100.0, lo_open=True)
    """Learning rate of the plain gradient step, in z-scored action units."""
    cost: KmCostConfig = field(default_factory=KmCostConfig)
    """C^km weights (91.2 / 2.88 / 3.06 / 0.1 / 0.001), mask exponent, discount gamma = 0.99."""
    grad_clip: float = bounded(1.0, 0.0, None, lo_open=True)
    """Inf-norm clip of each ego's gradient per iteration (scaled so max |g| <= clip); inf disables."""
    warm_start: bool = False
    """Start from the previous plan shifted by one step (zero action appended) instead of zeros."""
    action_mean: tuple[float, float] = ACTION_MEAN
    """Mean of (a0 [m/s^2], a1 [rad/s]) for the z-scoring (see the module docstring)."""
    action_std: tuple[float, float] = ACTION_STD
    """Std of (a0 [m/s^2], a1 [rad/s]) for the z-scoring (chosen, not fitted: module docstring)."""
    action_clip: float = bounded(3.0, 0.0, 100.0, lo_open=True)
    """The returned plan is clamped to mean +- action_clip * std."""
    dt: float = bounded(kinematics.DT, 0.0, 1.0, lo_open=True)
    """Time step [s]."""
    backend: str = "sparse"
    """'sparse' (hand-written gradient at the non-zero pixels) or 'autograd' (slow reference)."""
    chunk_egos: int = bounded(1, 1, 4096)
    """Egos optimised together by the sparse backend.  Their pixel lists share one padded length;
    on a CPU one ego at a time is fastest (measured: 9.1 / 9.6 / 11.2 ms per ego at B = 150 for
    1 / 2 / 4), since its lists stay in cache and need no padding to other egos' lengths.  Results
    do not depend on it beyond float rounding."""
    min_pixel: float = bounded(0.0, 0.0, 1.0, hi_open=True)
    """Opt-in approximation: frame values <= min_pixel count as 0.  0 (the default): the exact C^km.
    A learned model's frames are dense (its sigmoid never gives an exact 0, so every pixel of every
    channel is an entry of the sparse backend: ~5,600 per step against ~1,300 for a rendered frame);
    at 0.01 about a third of them remain, and a dropped pixel would have added at most
    0.01^p = 1e-4 of a full pixel's cost (p = 2)."""

    def __post_init__(self):
        if self.horizon < 2 or self.iterations < 0:
            raise ValueError(
                f"DfmKmMpcConfig: horizon must be >= 2 and iterations >= 0, got {self.horizon}, "
                f"{self.iterations}"
            )
        if not self.lr > 0 or not self.grad_clip > 0 or not self.action_clip > 0:
            raise ValueError("DfmKmMpcConfig: lr, grad_clip and action_clip must be > 0")
        if len(self.action_mean) != 2 or len(self.action_std) != 2 or min(self.action_std) <= 0:
            raise ValueError(
                f"DfmKmMpcConfig.action_mean/std: expected two values, std > 0, got "
                f"{self.action_mean}, {self.action_std}"
            )
        if not 0.0 <= self.min_pixel < 1.0:
            raise ValueError(f"DfmKmMpcConfig.min_pixel must be in [0, 1), got {self.min_pixel}")
        if self.chunk_egos < 1:
            raise ValueError(f"DfmKmMpcConfig.chunk_egos must be >= 1, got {self.chunk_egos}")
        if self.backend not in ("sparse", "autograd"):
            raise ValueError(f"DfmKmMpcConfig.backend: 'sparse' or 'autograd', got {self.backend!r}")


@dataclass(frozen=True)
class PlanResult:
    """One planning step for B egos."""

    actions: torch.Tensor
    """(B, T, 2) the optimised plan in physical units (a0 [m/s^2], a1 [rad/s]), clamped."""
    first: torch.Tensor
    """(B, 2) the action to execute now (actions[:, 0])."""
    cost: torch.Tensor
    """(B,) C^km total of the returned plan."""
    terms: dict[str, torch.Tensor]
    """Raw (unweighted) C^km terms of the returned plan, each (B,), keyed as ppuu.costs.KM_TERMS."""
    states: torch.Tensor
    """(B, T, 5) KM states after each planned action [world frame]."""
