"""Does a world model give the policy the right action gradient?  Each world's proximity-cost gradient
against the truth's, on val samples (issue 18 item 3).

MPUR learns from d(cost)/d(actions) through the world the policy is unrolled in.  For a fixed action
sequence a (B, T, 2) - the log's, or a policy's - this module computes that gradient through each
world and through the *truth*, and reports per world the per-sample cosine with the truth and the
magnitude ratio, over the samples whose truth gradient is non-zero (a car inside the mask somewhere
along the horizon).  Gradients are taken w.r.t. the normalised actions the policies output
(a = mean + std a_n with the policies' scale, std 1 m/s^2 and 0.05 rad/s; ppuu.train.policy), flattened
over (T, 2).

**The truth.**  In replay the other cars do not depend on the ego, so the log's own frames seen from
the KM poses s(a) are the true world.  Its gradient is taken the way the logged world takes it
(ppuu.train.logged_world): frame t is rendered (float, unquantised) around the detached KM pose s_t,
and the cost's mask is placed by the non-detached s_t relative to that render pose - C^km's masks
(`ppuu.costs.km_masks`) for the decoupled cost, PPUU's proximity mask moved the same way
(`placed_ppuu_proximity`) for the coupled methods' cost.  At the render pose either equals the cost of
the re-rendered frame, and its derivative is that of sliding the mask over the world instead of the
world under the mask; `finite_difference_check` compares it with central differences of the cost of
frames really re-rendered at perturbed actions.

**The worlds** (`WORLDS`; each with the cost its policy trains on):

* ``cfm`` (CFM PL, paper): the CFM's frames and states from the actions; PPUU proximity at the centre.
* ``cfm-km`` (CFM-KM PL, paper): the CFM-KM's frames conditioned on the KM states; PPUU proximity.
* ``dfm-km`` (DFM-KM PL, the paper's future work): the DFM-KM's frames around the zero-action reference
  poses (no gradient), C^km's proximity masks placed by the KM states relative to those poses.
* ``logged`` (DFM-KM PL ``--world logged``, beyond the paper): the truth's own path with the uint8
  frames of `LoggedScenes.render`, as `ppuu.train.policy.logged_unroll` trains it (it differs from the
  truth by the quantisation only).
* ``logged-reference`` (beyond the paper): the log's frames at the reference poses, C^km's masks placed
  relative to them - the DFM-KM's path with a perfect prediction.
* ``warped-dfm-km`` (beyond the paper; ppuu.train.warped_world): the DFM-KM's reference-pose frames
  resampled to the KM pose (grid_sample), PPUU proximity at the centre: the coupled methods' cost on a
  world whose ego-dependence is right by construction.
* ``warped-logged`` (beyond the paper): the same with the log's frames at the reference poses, the
  warped world's upper bound.

**Labels** (issue 18's bar): a world whose mean cosine with the truth is <= 0.5 on the samples with a
non-zero truth gradient cannot teach gap keeping; a policy trained through it is *lane-keeping-only*
(its lane and off-road terms are all its world teaches).  `WORLDS` records the measured cosine of each
world on the val split and the label that follows (docs/policies.md, "A true action gradient"); the
tests check that the label is the measurement's and that a measurement on other data agrees wherever
the recorded cosine is clear of the bar.

Command line (one thread; prints the JSON table, `--json` writes it):

    python -m ppuu.train.world_gradient --data /work/data/ds-boxes --samples 64 --horizon 15 \\
        --json docs/data/world-gradient.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field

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
from ppuu.dataset import CULL_RADIUS, EpisodeDataset, ego_centres
from ppuu.raster import render_static, render_vehicles
from ppuu.raster_spec import CH_VEHICLES, DEFAULT_SPEC, RasterSpec
from ppuu.train.policy import PolicyTrainConfig, ppuu_step_costs
from ppuu.train.warped_world import ReferenceFrames, dfm_km_reference, logged_reference
from ppuu.units import ACTION_MEAN, ACTION_STD

COSINE_BAR = 0.5
"""Issue 18: a world passes when its mean cosine with the truth exceeds this."""

MIN_TRUTH_NORM = 1e-9
"""Samples whose truth gradient norm is at most this (no car under the mask at any step) are left out."""

_SCALE = PolicyTrainConfig()
GAMMA = _SCALE.gamma
"""Per-step discount of the PPUU cost (as method_cost)."""


@dataclass(frozen=True)
class WorldSpec:
    """One world a policy may train through, named as the tables name it."""

    name: str
    """Key in the gradient table."""
    cost: str
    """"ppuu" (PPUU proximity at the raster centre, the coupled methods') or "km" (C^km's proximity)."""
    method: str
    """The policy method that trains through it (ppuu.control.catalog)."""
    paper: bool
    """True: the paper's set-up; False: beyond the paper."""
    label: str
    """How the tables name a policy trained through it (says "lane keeping only" where it is)."""
    model: str | None
    """The forward-model variant it needs (None: the log only)."""
    measured_cosine: float
    """Its mean cosine with the truth on the val split (docs/policies.md, "A true action gradient":
    `python -m ppuu.train.world_gradient --data /work/data/ds-boxes --samples 256 --horizon 15`, the
    shipped cpu forward models, the log's actions; docs/data/world-gradient.json); the label follows."""

    @property
    def lane_keeping_only(self) -> bool:
        """Issue 18's label: the measured cosine does not clear COSINE_BAR."""
        return not self.measured_cosine > COSINE_BAR


WORLDS: dict[str, WorldSpec] = {w.name: w for w in (
    WorldSpec("cfm", "ppuu", "cfm-pl", True, "CFM PL (paper; lane keeping only: wrong proximity gradient)",
              "cfm", 0.07),
    WorldSpec("cfm-km", "ppuu", "cfm-km-pl", True,
              "CFM-KM PL (paper; lane keeping only: wrong proximity gradient)", "cfm-km", -0.02),
    WorldSpec("dfm-km", "km", "dfm-km-pl", True, "DFM-KM PL, model world (the paper's future work)", "dfm-km",
              0.93),
    WorldSpec("logged", "km", "dfm-km-pl", False, "DFM-KM PL, logged world (beyond the paper)", None, 1.00),
    WorldSpec("logged-reference", "km", "dfm-km-pl", False,
              "DFM-KM PL, logged frames at the reference poses (beyond the paper)", None, 1.00),
    WorldSpec("warped-dfm-km", "ppuu", "cfm-km-pl", False,
              "CFM-KM PL through the warped DFM-KM (beyond the paper; lane keeping only with the shipped "
              "DFM-KM)", "dfm-km", 0.47),
    WorldSpec("warped-logged", "ppuu", "cfm-km-pl", False,
              "CFM-KM PL through the warped logged frames (upper bound, beyond the paper)", None, 0.78),
)}
"""The worlds measured, in table order."""

CLEAR_MARGIN = 0.2
"""A measured cosine this far from the bar is a clear label (the tests check it on other data too)."""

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
    actions of the policy unrolled in the logged world (`ppuu.train.policy.logged_unroll`)."""
    from ppuu.train.logged_world import LoggedWorldSource, frame_uniform_index
    from ppuu.train.policy import logged_unroll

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
    `ppuu.dataset.render_boxes` without its uint8 step, so finite differences see sub-count changes."""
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
    """(B, T) per-step costs -> (B,) sum_t gamma^(t+1) / T c_t (ppuu.train.policy.method_cost's)."""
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


# ------------------------------------------------------------------------------------------------
# The worlds


@dataclass
class WorldSet:
    """The forward models and the reference-pose frames of one probe (predicted once, as the trainers do).
    Mutable: the reference frames are computed on first use and kept."""

    probe: Probe
    models: dict = field(default_factory=dict)
    """variant ("cfm", "cfm-km", "dfm-km") -> a frozen ForwardModel in eval mode."""
    km_config: KmCostConfig = field(default_factory=KmCostConfig)
    _refs: dict = field(default_factory=dict)

    def available(self) -> list[str]:
        """The worlds of WORLDS whose model is loaded (or needs none)."""
        return [w.name for w in WORLDS.values() if w.model is None or w.model in self.models]

    def reference(self, source: str) -> ReferenceFrames:
        """The T frames around the reference poses: "dfm-km" (the learned model's) or "logged"."""
        if source not in self._refs:
            T, b = self.probe.horizon, self.probe.batch
            if source == "dfm-km":
                self._refs[source] = dfm_km_reference(self.models["dfm-km"], b, T)
            else:
                self._refs[source] = logged_reference(self.probe.scenes, b, T)
        return self._refs[source]

    def cost(self, world: str, actions_n: torch.Tensor) -> torch.Tensor:
        """(B,) the world's proximity cost of the normalised actions (B, T, 2), differentiable w.r.t. them
        along the path its policy trains through (module docstring).  The forward models run in float32
        (as trained); the KM, masks and warps in the actions' dtype."""
        b = self.probe.batch
        sizes = b.car_sizes
        spec = WORLDS[world]
        if world in ("cfm", "cfm-km"):
            fm = self.models[world]
            a32 = actions_n.to(torch.float32)
            if world == "cfm":
                r = fm.unroll(b.context_images, b.context_states, actions=denormalise(a32))
            else:
                r = fm.unroll(b.context_images, b.context_states, km_states=km_states(self.probe, a32))
            return discounted(ppuu_step_costs(r.images, r.states, sizes)["proximity"])
        s = km_states(self.probe, actions_n)
        sz = sizes.to(s.dtype)
        if world == "logged":
            frames = torch.stack([self.probe.scenes.render(t, s[:, t]) for t in range(s.shape[1])], 1)
            return km_cost(s, s.detach(), frames.to(s.dtype), sz[:, 0], sz[:, 1], actions_n,
                           self.km_config)["proximity"]
        if spec.cost == "km":
            ref = self.reference("dfm-km" if world == "dfm-km" else "logged")
            return km_cost(s, ref.ref_states.to(s.dtype), ref.frames.to(s.dtype), sz[:, 0], sz[:, 1],
                           actions_n, self.km_config)["proximity"]
        ref = self.reference("dfm-km" if world == "warped-dfm-km" else "logged")
        frames = ReferenceFrames(ref.frames.to(s.dtype), ref.ref_states.to(s.dtype), ref.lengths.to(s.dtype),
                                 ref.source).all(s)
        return discounted(ppuu_step_costs(frames, s, sz)["proximity"])


def subset(probe: Probe, idx: torch.Tensor) -> Probe:
    """The probe's samples idx (a 1-d long tensor), in that order."""
    b = Batch(**{k: v[idx] for k, v in probe.batch.__dict__.items()})
    return Probe(b, probe.scenes.subset(idx.numpy()), probe.actions_n[idx], probe.source)


def action_gradient(cost_fn, actions_n: torch.Tensor) -> torch.Tensor:
    """d cost_b / d actions_n[b] (B, T, 2) of a per-sample cost function (B,): one backward of the sum
    (the samples are independent: eval mode, no batch statistics)."""
    a = actions_n.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(cost_fn(a).sum(), a)
    return g.to(torch.float64)


def compare(g: torch.Tensor, g_true: torch.Tensor, min_norm: float = MIN_TRUTH_NORM) -> dict:
    """Per-sample cosine and magnitude ratio of gradients (B, T, 2) against the truth's, over the samples
    whose truth norm exceeds min_norm; also the mean cosines of the acceleration and the turn parts
    alone, each over the samples whose truth has that part (PPUU's mask is flat across the ego's width,
    so a car in the ego's own lane gives no turn gradient at all)."""
    tiny = 1e-30

    def cos(a, b):
        return (a * b).sum(1) / (a.norm(dim=1) * b.norm(dim=1) + tiny)

    def part_mean(k: int) -> tuple[float, int]:
        a, b = g[..., k], g_true[..., k]
        has = b.norm(dim=1) > min_norm
        return (float(cos(a, b)[has].mean()) if bool(has.any()) else math.nan), int(has.sum())

    gf, tf = g.flatten(1), g_true.flatten(1)
    tn = tf.norm(dim=1)
    keep = tn > min_norm
    n = int(keep.sum())
    c = cos(gf, tf)[keep]
    ratio = (gf.norm(dim=1) / (tn + tiny))[keep]
    (acc, n_acc), (turn, n_turn) = part_mean(0), part_mean(1)
    out = {"samples": len(g), "nonzero": n, "accel_cosine_mean": acc, "accel_samples": n_acc,
           "turn_cosine_mean": turn, "turn_samples": n_turn}
    if n == 0:
        return {**out, "cosine_mean": math.nan, "cosine_median": math.nan, "positive_fraction": math.nan,
                "ratio_median": math.nan, "cosines": []}
    return {**out, "cosine_mean": float(c.mean()), "cosine_median": float(c.median()),
            "positive_fraction": float((c > 0).double().mean()), "ratio_median": float(ratio.median()),
            "cosines": [round(float(v), 4) for v in c]}


def gradient_table(worlds: WorldSet, names: list[str] | None = None) -> dict:
    """Each world's gradient against the truth of its cost kind (`compare`), with its label
    ("lane_keeping_only": measured mean cosine <= COSINE_BAR, "declared": what WORLDS says)."""
    probe = worlds.probe
    names = worlds.available() if names is None else names
    truth = {k: action_gradient(lambda a, k=k: truth_cost(probe, a, k, worlds.km_config), probe.actions_n)
             for k in sorted({WORLDS[n].cost for n in names})}
    out = {"samples": len(probe), "horizon": probe.horizon, "actions": probe.source, "cosine_bar": COSINE_BAR,
           "truth": {k: {"nonzero": int((g.flatten(1).norm(dim=1) > MIN_TRUTH_NORM).sum()),
                         "norm_median": float(g.flatten(1).norm(dim=1).median())} for k, g in truth.items()},
           "worlds": {}}
    for name in names:
        spec = WORLDS[name]
        g = action_gradient(lambda a, name=name: worlds.cost(name, a), probe.actions_n)
        row = compare(g, truth[spec.cost])
        measured = not (row["cosine_mean"] > COSINE_BAR)
        out["worlds"][name] = {"label": spec.label, "method": spec.method, "cost": spec.cost,
                               "paper": spec.paper, **row, "lane_keeping_only": measured,
                               "declared_lane_keeping_only": spec.lane_keeping_only,
                               "declared_cosine": spec.measured_cosine}
    return out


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


# ------------------------------------------------------------------------------------------------
# Command line


def load_worlds(probe: Probe, models: dict[str, str]) -> WorldSet:
    """A WorldSet with the forward models of `models` (variant -> checkpoint path or shipped name)."""
    from pathlib import Path

    from ppuu.models import load_forward_model, shipped_checkpoint

    loaded = {}
    for variant, where in models.items():
        path = where if Path(where).with_suffix(".safetensors").exists() or Path(where).exists() \
            else shipped_checkpoint(where)
        fm = load_forward_model(path).eval()
        if fm.config.variant != variant:
            raise ValueError(f"{where}: a {fm.config.variant} model, not a {variant} one")
        for p in fm.parameters():
            p.requires_grad_(False)
        loaded[variant] = fm
    return WorldSet(probe, loaded)


SHIPPED_MODELS = {"cfm": "cfm-cpu", "cfm-km": "cfm-km-cpu", "dfm-km": "dfm-km-cpu"}
"""The forward models the shipped policies trained through (ppuu/assets/forward)."""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ppuu.train.world_gradient", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="a dataset directory (boxes-only builds suffice)")
    p.add_argument("--samples", type=int, default=64, help="val samples (frame-uniform, max drift 0.5 m)")
    p.add_argument("--horizon", type=int, default=15, help="T unrolled steps (the cpu preset's 15)")
    p.add_argument("--seed", type=int, default=0, help="seed of the val samples")
    p.add_argument("--policy", default=None, help="differentiate at this policy's actions (a checkpoint) "
                   "unrolled in the logged world, instead of the log's")
    p.add_argument("--model", action="append", default=[], help="VARIANT=CHECKPOINT (repeatable; default "
                   "the shipped cpu models)")
    p.add_argument("--fd-eps", type=float, default=None, help="finite-difference step (normalised actions; "
                   "default FD_EPS of the cost)")
    p.add_argument("--fd-samples", type=int, default=8, help="samples of the finite-difference check")
    p.add_argument("--json", default=None, help="also write the table here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from ppuu.dataset import open_dataset

    models = dict(SHIPPED_MODELS)
    for spec in args.model:
        k, sep, v = spec.partition("=")
        if not sep or k not in SHIPPED_MODELS:
            p.error(f"--model {spec!r}: VARIANT=CHECKPOINT with VARIANT one of {', '.join(SHIPPED_MODELS)}")
        models[k] = v
    ds = open_dataset(args.data)
    policy = None
    if args.policy is not None:
        from ppuu.models.policy import load_policy

        policy = load_policy(args.policy)
    probe = make_probe(ds, args.samples, args.horizon, args.seed, policy)
    worlds = load_worlds(probe, models)
    table = gradient_table(worlds)
    table.update({"data": str(ds.root), "seed": args.seed, "models": models, "policy": args.policy})
    table["finite_differences"] = {k: finite_difference_check(probe, k, args.fd_eps, samples=args.fd_samples)
                                   for k in TRUTH_KINDS}
    text = json.dumps(_json_safe(table), indent=1, allow_nan=False)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


def _json_safe(obj):
    """NaN (no sample to average over) -> null, so the table is strict JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def summary_rows(table: dict) -> list[str]:
    """Markdown rows of a gradient table (as `gradient_table` returns it, or its JSON): world, cost,
    samples, mean / median cosine, accel / turn cosine, magnitude ratio, label."""

    def f(x, spec=".2f"):
        return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)

    rows = ["| world | cost | samples (non-zero truth) | cosine mean / median | accel / turn cosine | "
            "magnitude ratio (median) | lane keeping only |", "|---|---|---:|---:|---:|---:|---|"]
    for name, r in table["worlds"].items():
        rows.append(f"| {name} | {r['cost']} | {r['samples']} ({r['nonzero']}) | {f(r['cosine_mean'])} / "
                    f"{f(r['cosine_median'])} | {f(r['accel_cosine_mean'])} / {f(r['turn_cosine_mean'])} | "
                    f"{f(r['ratio_median'], '.3g')} | {'yes' if r['lane_keeping_only'] else 'no'} |")
    return rows


if __name__ == "__main__":
    sys.exit(main())
