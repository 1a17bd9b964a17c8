"""The truth of ppuu.train.world_gradient's measurement (its docstring says how the truth is taken): the
probe (val samples, the log's other cars of their target frames and the actions to differentiate at),
the log's frames re-rendered around the KM poses and the true proximity cost on them (`truth_cost`), the
action gradient of a per-sample cost, and the finite-difference check of the truth's gradient against
frames really re-rendered at perturbed actions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ppuu import kinematics
from ppuu.batch import Batch
from ppuu.costs import (
    PPUU_OVERLAP,
    PPUU_SAFE_MARGIN,
    PPUU_SAFE_TIME,
    KmCostConfig,
    km_cost,
    pose_in_reference,
)
from ppuu.dataset import EpisodeDataset
from ppuu.dataset_render import CULL_RADIUS, ego_centres
from ppuu.raster import render_static, render_vehicles
from ppuu.raster_spec import CH_VEHICLES, DEFAULT_SPEC, RasterSpec
from ppuu.train.policy_config import PolicyTrainConfig
from ppuu.units import ACTION_MEAN, ACTION_STD

MIN_TRUTH_NORM = 1e-9
"""Samples whose truth gradient norm is at most this (no car under the mask at any step) are left out."""

_SCALE = PolicyTrainConfig()
GAMMA = _SCALE.gamma
"""Per-step discount of the PPUU cost (as method_cost)."""

TRUTH_KINDS = ("ppuu", "km")


# ------------------------------------------------------------------------------------------------
# The probe: samples, their logged scenes and the actions the gradient is taken at


@dataclass(frozen=True)
class Probe:
    """B val samples, the log's other cars of their T target frames and the actions to differentiate at."""

    batch: Batch
    """Context (frames, states, ego, sizes) and the logged actions (B, T, 2)."""
    scenes: object
    """ppuu.train.logged_world.LoggedScenes of the T target frames."""
    actions_n: torch.Tensor
    """(B, T, 2) float64 normalised actions the gradients are taken at (the policies' scale)."""
    source: str
    """Where the actions come from ("logged", or a policy's path)."""

    @property
    def horizon(self) -> int:
        return self.actions_n.shape[1]

    def __len__(self) -> int:
        return self.actions_n.shape[0]


def normalise(actions: torch.Tensor) -> torch.Tensor:
    """Raw actions (..., 2) [m/s^2, rad/s] -> the policies' normalised actions."""
    # The policies' action scale (ppuu.units): a = mean + std a_n.
    m = torch.tensor(ACTION_MEAN, dtype=actions.dtype)
    s = torch.tensor(ACTION_STD, dtype=actions.dtype)
    return (actions - m) / s


def denormalise(actions_n: torch.Tensor) -> torch.Tensor:
    """The policies' normalised actions (..., 2) -> raw (a0 [m/s^2], a1 [rad/s])."""
    m = torch.tensor(ACTION_MEAN, dtype=actions_n.dtype)
    s = torch.tensor(ACTION_STD, dtype=actions_n.dtype)
    return m + s * actions_n


def make_probe(dataset: EpisodeDataset, samples: int, horizon: int, seed: int = 0, policy=None,
               max_drift: float | None = 0.5, clip: float = 3.0, split: str = "val") -> Probe:
    """A batch of the logged world (as ppuu.train.logged_world.LoggedWorldSource.val_batch draws it:
    frame-uniform within max_drift [m] of the log, from `seed`; the val split unless told; 20 context
    frames, the policies' window) and the actions to differentiate at: the log's (normalised, clamped to
    +-clip, what a policy could execute), or, with `policy` (a PolicyNet, put in eval mode), the executed
    actions of the policy unrolled in the logged world (`ppuu.train.mpur.logged_unroll`)."""
    from ppuu.train.logged_world import LoggedWorldSource, frame_uniform_index
    from ppuu.train.mpur import logged_unroll

    src = LoggedWorldSource(dataset, val_seed=seed, max_drift=max_drift)
    g = torch.Generator().manual_seed(seed)
    item = src.batch_of(frame_uniform_index(dataset, split, samples, g, 20, horizon, max_drift))
    batch, scenes = item.batch, item.scenes
    if policy is None:
        a_n = normalise(batch.actions.to(torch.float64)).clamp(-clip, clip)
        source = "logged"
    else:
        with torch.no_grad():
            u = logged_unroll(policy.eval(), batch, scenes, horizon)
        a_n = normalise(u.actions.to(torch.float64))
        source = "policy"
    return Probe(batch, scenes, a_n, source)


# ------------------------------------------------------------------------------------------------
# The truth


@torch.no_grad()
def render_logged(scenes, states: torch.Tensor) -> torch.Tensor:
    """float32 (B, T, 3, rows, cols) in [0, 1], not quantised: target frame t of sample b of the logged
    scenes seen from the ego state states[b, t] (B, T, 5) (rear centre; detached).  The renderer of
    `ppuu.dataset_render.render_boxes` without its uint8 step, so finite differences see sub-count changes."""
    b, T = states.shape[:2]
    s = states.detach().reshape(b * T, 5).to(torch.float64)
    lengths = scenes.lengths.to(torch.float64).repeat_interleave(T)
    c = ego_centres(s, lengths).to(torch.float32)
    h = s[:, 2:4].to(torch.float32)
    boxes = scenes.boxes[:, :T].reshape(b * T, -1, scenes.boxes.shape[-1])[..., :6]
    mask = scenes.mask[:, :T].reshape(b * T, -1)
    mask = mask & ((boxes[..., 0] - c[:, None, 0]).abs() < CULL_RADIUS) \
        & ((boxes[..., 1] - c[:, None, 1]).abs() < CULL_RADIUS)
    static = render_static(scenes.dataset.static_map, c, h)
    cars = render_vehicles(c, h, boxes, mask, scenes.dataset.static_map.spec)
    out = torch.stack([static[:, 0], cars, static[:, 1]], dim=1)
    return out.view(b, T, *out.shape[1:])


def placed_ppuu_proximity(frames: torch.Tensor, states: torch.Tensor, ref_states: torch.Tensor,
                          lengths: torch.Tensor, widths: torch.Tensor, speeds: torch.Tensor,
                          spec: RasterSpec = DEFAULT_SPEC) -> torch.Tensor:
    """PPUU's proximity (ppuu.costs.ppuu_cost) of an ego in `states` read off frames rendered around
    `ref_states` (both (..., 5), ref detached): the mask max_ij P_x P_y G_ij evaluated at each pixel's
    offsets (B_1, B_2) from the ego in its own frame, as C^km's masks are placed (ppuu.costs module
    docstring).  frames (..., 3, rows, cols); lengths, widths [m] and speeds [m/s] broadcastable to
    (...).  Returns (...).  Equal to ppuu_cost's proximity when states == ref_states; differentiable
    w.r.t. states (the mask slides over the fixed frame)."""
    dtype = states.dtype
    lead = states.shape[:-1]
    L = torch.as_tensor(lengths, dtype=dtype).expand(lead)
    W = torch.as_tensor(widths, dtype=dtype).expand(lead)
    v = torch.as_tensor(speeds, dtype=dtype).expand(lead).detach()
    c, s, e1, e2 = (q[..., None, None] for q in pose_in_reference(states, ref_states, L))
    fwd, left = spec.pixel_offsets(dtype=dtype, device=states.device)
    f, lft = fwd[:, None], left[None, :]
    b1 = c * f + s * lft - e1
    b2 = -s * f + c * lft - e2
    hx = ((L - PPUU_OVERLAP).clamp_min(0.0) / 2)[..., None, None]
    safe = (PPUU_SAFE_TIME * v.abs() + PPUU_SAFE_MARGIN)[..., None, None]
    px = (1 - (b1.abs() - hx) / safe).clamp(0.0, 1.0)
    Wb = W[..., None, None]
    hy = (Wb - PPUU_OVERLAP).clamp_min(0.0) / 2
    py = ((Wb - b2.abs()) / (Wb - hy)).clamp(0.0, 1.0)
    return (px * py * frames[..., CH_VEHICLES, :, :].to(dtype)).amax(dim=(-2, -1))


def discounted(per_step: torch.Tensor, gamma: float = GAMMA) -> torch.Tensor:
    """(B, T) per-step costs -> (B,) sum_t gamma^(t+1) / T c_t (ppuu.train.mpur.method_cost's)."""
    T = per_step.shape[1]
    t = torch.arange(1, T + 1, dtype=per_step.dtype)
    return (per_step * (gamma ** t / T)).sum(1)


def km_states(probe: Probe, actions_n: torch.Tensor) -> torch.Tensor:
    """(B, T, 5) KM states after each action from the last context state, in the actions' dtype."""
    last = probe.batch.context_states[:, -1].to(actions_n.dtype)
    return kinematics.rollout(last, denormalise(actions_n))


def truth_cost(probe: Probe, actions_n: torch.Tensor, kind: str, km_config: KmCostConfig | None = None,
               speeds: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) the true proximity cost of the actions: the log's frames re-rendered around the KM poses,
    the mask placed by the (non-detached) KM states relative to those render poses.  kind "ppuu": the
    discounted PPUU proximity (the coupled methods' term); "km": C^km's proximity term.

    speeds (B, T) [m/s]: the speeds that size the masks (detached in every trainer); None: the KM
    states' own.  A finite difference holds them at the unperturbed actions' speeds, so that it measures
    what the gradient measures (the masks' reach does not shrink by braking in the cost's eyes)."""
    s = km_states(probe, actions_n)
    v = (s[..., 4] if speeds is None else speeds.to(s.dtype)).detach()
    frames = render_logged(probe.scenes, s).to(s.dtype)
    sizes = probe.batch.car_sizes.to(s.dtype)
    if kind == "ppuu":
        p = placed_ppuu_proximity(frames, s, s.detach(), sizes[:, 0:1], sizes[:, 1:2], v)
        return discounted(p)
    if kind == "km":
        # km_cost reads the speed from the states only to size (and normalise) the masks.
        s_cost = torch.cat([s[..., :4], v[..., None]], dim=-1)
        return km_cost(s_cost, s.detach(), frames, sizes[:, 0], sizes[:, 1], actions_n,
                       km_config or KmCostConfig())["proximity"]
    raise ValueError(f"kind must be one of {TRUTH_KINDS}, got {kind!r}")


def subset(probe: Probe, idx: torch.Tensor) -> Probe:
    """The probe's samples idx (a 1-d long tensor), in that order."""
    b = probe.batch.subset(idx)
    return Probe(b, probe.scenes.subset(idx.numpy()), probe.actions_n[idx], probe.source)


def action_gradient(cost_fn, actions_n: torch.Tensor) -> torch.Tensor:
    """d cost_b / d actions_n[b] (B, T, 2) of a per-sample cost function (B,): one backward of the sum
    (the samples are independent: eval mode, no batch statistics)."""
    a = actions_n.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(cost_fn(a).sum(), a)
    return g.to(torch.float64)


# ------------------------------------------------------------------------------------------------
# Finite differences of the truth


def fd_directions(g_true: torch.Tensor) -> dict[str, torch.Tensor]:
    """Unit directions (B, T, 2) per sample in the normalised actions: the truth gradient's, harder braking
    at every step, and turning left at every step (where the gradient is 0, its direction is braking)."""
    b, T = g_true.shape[:2]
    brake = torch.zeros_like(g_true)
    brake[..., 0] = -1.0 / math.sqrt(T)
    left = torch.zeros_like(g_true)
    left[..., 1] = 1.0 / math.sqrt(T)
    n = g_true.flatten(1).norm(dim=1)[:, None, None]
    grad = torch.where(n > MIN_TRUTH_NORM, g_true / n.clamp_min(1e-300), brake)
    return {"gradient": grad, "brake": brake, "left": left}


FD_EPS = {"ppuu": 2.0, "km": 4.0}
"""Finite-difference steps (normalised action units along a unit direction over (T, 2)): at T = 15 a
step of 4 along "brake" is -1 m/s^2 for 1.5 s, 1.1 m at the end.  The re-rendered cost is pixelised (its
exact derivative is that of a mask constant over each pixel, and PPUU's max sits on one pixel), so the
step must move the poses by a good part of a 0.617 m pixel to measure the slope the gradient has."""


def finite_difference_check(probe: Probe, kind: str, eps: float | None = None,
                            km_config: KmCostConfig | None = None, samples: int | None = None) -> dict:
    """The truth's directional derivatives g . v along each sample's `fd_directions` against central
    differences (C(a + eps v) - C(a - eps v)) / (2 eps) of the cost of frames *re-rendered* at the
    perturbed KM poses (all samples perturbed at once, each along its own direction; the masks sized by
    the unperturbed speeds, as the gradient's are).  eps in normalised action units along a unit
    direction over (T, 2).  Returns per direction the analytic and numeric values of the samples with a
    non-zero truth gradient and their median relative error, and the cosine of all analytic values
    against all numeric ones.  eps None: FD_EPS[kind]; samples: at most this many of the samples with a
    non-zero truth gradient (the first ones)."""
    eps = FD_EPS[kind] if eps is None else eps
    g = action_gradient(lambda x: truth_cost(probe, x, kind, km_config), probe.actions_n)
    keep = g.flatten(1).norm(dim=1) > MIN_TRUTH_NORM
    if not bool(keep.any()):  # nothing to check: no sample's truth gradient is non-zero
        return {"kind": kind, "eps": eps, "nonzero": 0, "directions": {}, "cosine": math.nan}
    if samples is not None:
        idx = torch.nonzero(keep).flatten()[:samples]
        probe, g = subset(probe, idx), g[idx]
        keep = torch.ones(len(idx), dtype=torch.bool)
    a = probe.actions_n
    v0 = km_states(probe, a)[..., 4]
    out = {"kind": kind, "eps": eps, "nonzero": int(keep.sum()), "directions": {}}
    ana_all, num_all = [], []
    with torch.no_grad():
        for name, v in fd_directions(g).items():
            ana = (g * v).sum(dim=(1, 2))[keep]
            hi = truth_cost(probe, a + eps * v, kind, km_config, v0)
            lo = truth_cost(probe, a - eps * v, kind, km_config, v0)
            num = ((hi - lo) / (2 * eps))[keep]
            rel = (ana - num).abs() / torch.maximum(ana.abs(), num.abs()).clamp_min(1e-12)
            out["directions"][name] = {
                "analytic": [float(x) for x in ana], "numeric": [float(x) for x in num],
                "relative_error_median": float(rel.median()) if len(rel) else math.nan}
            ana_all.append(ana)
            num_all.append(num)
    A, N = torch.cat(ana_all), torch.cat(num_all)
    out["cosine"] = float((A * N).sum() / (A.norm() * N.norm() + 1e-30)) if len(A) else math.nan
    return out

