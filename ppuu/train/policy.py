"""Policy learning by back-propagation through frozen models (MPUR, reference digest §5), three methods.

From a dataset context (20 frames + the ego footprint, 20 ego states) the policy is unrolled for T steps:
at step t it sees its current window and outputs a normalised action a_t; then

* ``cfm-pl``    (Henaff et al. 2019): the CFM predicts the next frame *and* ego state from a_t;
  cost per step C = C_prox + 0.2 C_lane (PPUU; no off-road term), plus the uncertainty regulariser;
* ``cfm-km-pl`` (paper, CFM-KM PL): the kinematic model gives the next ego state s_{t+1} = KM(s_t, a_t),
  the CFM-KM predicts the next frame conditioned on it; C = C_prox + 0.2 C_lane + 1.0 C_offroad (the
  off-road term added, PPUU's lambda_o), plus the uncertainty regulariser;
* ``dfm-km-pl`` (the paper's future work): the DFM-KM predicts the T frames once, under no_grad, for the
  zero-action reference trajectory (they do not depend on the policy); the ego moves in them by the
  kinematic model, and C^km (ppuu.costs.km_cost, the DFM-KM MPC's weights, masks shifted relative to the
  reference poses) is back-propagated through the kinematic model only - DFM-KM MPC amortised into a
  network.  The policy's window holds the predicted (reference-centred) frames and its KM states, as
  the planner's inputs do.

*Worlds* (`PolicyTrainConfig.world`, `WORLDS`): "model" - each method's own forward model, as above (the
paper's); "logged" - dfm-km-pl against the log's other cars rendered at its own KM poses (`logged_unroll`,
ppuu.train.logged_world); "warped-dfm-km" and "warped-logged" - cfm-km-pl through a *warped* world
(ppuu.train.warped_world; beyond the paper): once per batch the frozen DFM-KM's T frames (z of the step, no
gradient) or the log's frames are taken around the zero-action reference poses, and at each step frame t
is resampled (grid_sample) to the ego's non-detached KM state, so the frame moves with the ego as a
re-rendered world does and the PPUU cost at the raster centre has the right ego-dependence.  Its cost is
cfm-km-pl's own (no C^km masks placed by the state: the frame already moves with it); no uncertainty
regulariser (the world is no dropout model of the actions).  The names are those of
ppuu.train.world_gradient.WORLDS, which measures each world's action gradient against the truth.

The PPUU costs (ppuu.costs.ppuu_cost) are read off the predicted frames around the predicted ego pose;
the speed that sizes the proximity mask is detached (paper: with a CFM the cost is not differentiable
w.r.t. the ego state; gradients reach the policy through the frames).  Every per-step cost is discounted
gamma^(t+1) and averaged over the T steps.

*Uncertainty regulariser* (PPUU): the same actions are unrolled through the forward model n_models
times with dropout on (MC dropout, the same z); the per-step variances across the samples of the images
(pixel mean), of the combined cost p + lambda_l lane + lambda_o off, and (CFM) of the z-scored states
are z-scored per time step against statistics measured first on expert (logged) actions, and
U = sum over terms of mean(relu(z - hinge)), hinge 0.5, weight u_reg 0.05.

*Imitation warm start* (opt-in, `imitation_steps`; a deviation from PPUU, which starts MPUR from random
weights): the first k steps minimise instead the squared error between the policy's normalised action
on the context and the logged action of the context's last frame, normalised the same way (clamped to
+-action_clip), i.e. behaviour cloning; MPUR then starts from a policy that drives roughly as the log
does.  The cpu preset's few hundred MPUR steps cannot move a randomly initialised policy far
(docs/policies.md).

Schedule: Adam, lr dropped by lr_decay after lr_decay_at of the run (paper: 1e-4, /10 after 70 %),
gradient-norm clip.  Determinism and resume as the forward models' loop (ppuu.train.forward): batch,
latent noise and dropout of step k come from seeds of (seed, k) alone.  Output directory:

* ``last.*``: the policy at the last validation; ``train_state.*``: optimiser, counters, u-statistics;
* ``model.*``: the final policy, provenance and validation metrics; ``log.csv``, ``val.csv``.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from tqdm import tqdm

from ppuu import checkpoints, kinematics
from ppuu.batch import Batch, Normaliser, with_ego
from ppuu.control.catalog import fm_variants
from ppuu.costs import KmCostConfig, km_cost, ppuu_cost
from ppuu.models import ForwardModel
from ppuu.models.config import config_from_dict
from ppuu.models.policy import PolicyConfig, PolicyNet, load_policy, save_policy
from ppuu.train.common import (
    csv_append,
    end_run,
    optimizer_tensors,
    prepare_logs,
    restore_optimizer,
    step_seed,
    stop_reason,
)
from ppuu.train.forward import BatchSource
from ppuu.train.unroll import PolicyWindow, Unroll, kinematic_unroll
from ppuu.train.warped_world import dfm_km_reference, logged_reference, warped_unroll
from ppuu.units import ACTION_MEAN, ACTION_STD

STATE_KIND = "policy-train-state"
WORLDS = ("model", "logged", "warped-dfm-km", "warped-logged")
"""What a policy unrolls through (PolicyTrainConfig.world; module docstring)."""
WORLD_METHOD = {"logged": "dfm-km-pl", "warped-dfm-km": "cfm-km-pl", "warped-logged": "cfm-km-pl"}
"""The one method each world but "model" (every method's) trains."""
WARPED_WORLDS = ("warped-dfm-km", "warped-logged")
"""The worlds resampled to the ego's KM pose (ppuu.train.warped_world)."""
LOGGED_WORLDS = ("logged", "warped-logged")
"""The worlds read off the log: their source must be a `LoggedWorldSource`."""

FM_VARIANT = fm_variants()
"""The forward-model variant each policy method learns through (ppuu.control.catalog)."""
METHODS = tuple(FM_VARIANT)
"""The learned-policy methods (ppuu.control.catalog's policies)."""


@dataclass(frozen=True)
class PolicyTrainConfig:
    """Schedule and cost of policy learning (defaults: the paper preset)."""

    batch_size: int = 6
    """Samples per step (PPUU: 6; the paper's CFM-KM PL: 10)."""
    n_pred: int = 30
    """Unrolled steps T [frames of 0.1 s] (PPUU: 30)."""
    lr: float = 1e-4
    """Adam learning rate (paper: 1e-4)."""
    lr_decay_at: float = 0.7
    """Fraction of the run (steps, or the time budget) after which the lr is multiplied by lr_decay."""
    lr_decay: float = 0.1
    """Factor of that drop (paper: /10 after 70 %)."""
    grad_clip: float = 50.0
    """Gradient-norm clip (PPUU: 50)."""
    steps: int = 70_000
    """Optimisation steps (paper: 70k); a time budget may end the run earlier."""
    val_every: int = 5000
    """Validate and checkpoint every this many steps."""
    val_samples: int = 32
    """Samples of the fixed validation batch (val split)."""
    gamma: float = 0.99
    """Per-step discount of the costs: step t (0-based) weighted gamma^(t+1)."""
    lambda_lane: float = 0.2
    """Weight of C_lane (PPUU: 0.2)."""
    lambda_offroad: float = -1.0
    """Weight of C_offroad; < 0: the method's default (cfm-pl 0, cfm-km-pl 1.0)."""
    u_reg: float = 0.05
    """Weight of the uncertainty regulariser (PPUU: 0.05; 0 disables it).  Not used by dfm-km-pl."""
    u_hinge: float = 0.5
    """Hinge of the z-scored variances (PPUU: 0.5)."""
    n_models: int = 10
    """MC-dropout samples of the regulariser (PPUU: 10)."""
    u_stats_batches: int = 50
    """Batches of expert actions the variance statistics are estimated on (PPUU: 50)."""
    action_mean: tuple[float, float] = ACTION_MEAN
    """Mean of (a0 [m/s^2], a1 [rad/s]) the policy's outputs are un-normalised with."""
    action_std: tuple[float, float] = ACTION_STD
    """Std of the same; the +-3 std clamp bounds the executed action to +-3 m/s^2, +-0.15 rad/s.  The
    DFM-KM MPC's scale (ppuu.mpc: chosen, not fitted): the learning data's own std (0.33 m/s^2, 0.012
    rad/s) would cap braking at 1 m/s^2 and the turn at 0.035 rad/s - no escape from a braking leader.
    Empty: the forward model's (the dataset's) statistics, as PPUU."""
    clip_weight: float = 1.0
    """Weight of the clip penalty mean(relu(|a_n| - 3)^2).  The unroll executes the clamped action (what
    the controller executes); the clamp has no gradient outside +-3, the penalty brings the raw output
    back inside, where it has.  Without it the KM methods' raw outputs ran away (to ~300 std within 300
    steps: an ego accelerated out of the raster has no mask over any obstacle)."""
    km_cost: KmCostConfig = field(default_factory=KmCostConfig)
    """C^km of dfm-km-pl (the DFM-KM MPC's weights 91.2 / 2.88 / 3.06 / 0.1 / 0.001)."""
    imitation_steps: int = 0
    """Steps of behaviour cloning before MPUR (module docstring; 0: none, as PPUU).  They count in
    `steps` and in the time budget."""
    world: str = "model"
    """What the policy unrolls through (`WORLDS`, module docstring): "model" (the method's frozen forward
    model; dfm-km-pl: the DFM-KM's frames around the zero-action reference poses), "logged" (dfm-km-pl:
    the log's other cars rendered at the policy's own KM poses, ppuu.train.logged_world), "warped-dfm-km"
    or "warped-logged" (cfm-km-pl: the DFM-KM's or the log's reference-pose frames resampled to its KM
    pose, ppuu.train.warped_world).  The logged ones need a `LoggedWorldSource`."""
    anchor_weight: float = 0.0
    """Weight of the behaviour-cloning anchor kept in the MPUR loss: the imitation error of the first
    unrolled action (ppuu.train.logged_world; 0: none, as PPUU)."""

    def __post_init__(self):
        if self.imitation_steps < 0:
            raise ValueError("PolicyTrainConfig: imitation_steps must be >= 0")
        if min(self.batch_size, self.n_pred, self.steps, self.val_every, self.val_samples) < 1:
            raise ValueError("PolicyTrainConfig: batch_size, n_pred, steps, val_every and val_samples must "
                             "be >= 1")
        if self.n_models < 2 or self.u_stats_batches < 1:
            raise ValueError("PolicyTrainConfig: n_models must be >= 2 (a variance), u_stats_batches >= 1")
        if self.action_std and (len(self.action_std) != 2 or len(self.action_mean) != 2
                                or min(self.action_std) <= 0):
            raise ValueError("PolicyTrainConfig.action_mean/std: two values each, std > 0 (or both empty)")
        if not 0.0 < self.gamma <= 1.0 or not 0.0 <= self.lr_decay_at <= 1.0 or not self.lr > 0:
            raise ValueError("PolicyTrainConfig: gamma in (0, 1], lr_decay_at in [0, 1], lr > 0")
        if self.world not in WORLDS or self.anchor_weight < 0:
            raise ValueError(f"PolicyTrainConfig: world must be one of {WORLDS}, anchor_weight >= 0")

    def offroad_weight(self, method: str) -> float:
        if self.lambda_offroad >= 0:
            return self.lambda_offroad
        return 0.0 if method == "cfm-pl" else 1.0

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> PolicyTrainConfig:
        d = dict(d)
        for k in ("action_mean", "action_std"):
            if isinstance(d.get(k), list):
                d[k] = tuple(d[k])
        if isinstance(d.get("km_cost"), dict):
            raw = dict(d["km_cost"])
            raw.pop("raster", None)  # the default geometry (not an option)
            d["km_cost"] = KmCostConfig(**raw)
        return config_from_dict(PolicyTrainConfig, d, "policy training config")


TRAIN_PRESETS: dict[str, PolicyTrainConfig] = {
    "tiny": PolicyTrainConfig(batch_size=2, n_pred=3, lr=1e-3, steps=12, val_every=6, val_samples=2,
                              n_models=2, u_stats_batches=2),
    # Sized by measurement on the shared 2-core machine (docs/policies.md): ~1-3 s per step at batch 8,
    # T = 15 with the cpu forward models, so a run of a few minutes is a few hundred steps; the lr is
    # raised from the paper's 1e-4 (tuned for 70k steps) for a ~200x shorter run, with the same /10
    # after 70 %.  The regulariser uses 3 dropout samples instead of 10 (its cost is n_models unrolls).
    "cpu": PolicyTrainConfig(batch_size=8, n_pred=15, lr=1e-3, steps=100_000, val_every=50, val_samples=16,
                             n_models=3, u_stats_batches=4),
    "paper": PolicyTrainConfig(),
}


def train_config(preset: str, **overrides) -> PolicyTrainConfig:
    if preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; available: {', '.join(TRAIN_PRESETS)}")
    return replace(TRAIN_PRESETS[preset], **overrides)


# ------------------------------------------------------------------------------------------------
# Unrolls and costs


def _discount(T: int, gamma: float, like: torch.Tensor) -> torch.Tensor:
    t = torch.arange(1, T + 1, dtype=like.dtype, device=like.device)
    return torch.as_tensor(gamma, dtype=like.dtype, device=like.device).pow(t) / T


def logged_unroll(policy: PolicyNet, batch: Batch, scenes, T: int) -> Unroll:
    """dfm-km-pl against the logged world (ppuu.train.logged_world): at step t the policy acts on its
    window, the kinematic model moves it, and the log's other cars of target frame t are rendered around
    its new (detached) pose; that frame enters its window and the cost.  The reference poses are the KM
    states themselves, detached."""
    u, st = kinematic_unroll(policy, batch, T, scenes.render)
    return replace(u, ref_states=st.detach())


def anchor_loss(policy: PolicyNet, u: Unroll, batch: Batch) -> torch.Tensor:
    """The behaviour-cloning anchor: squared error of the first unrolled (normalised) action against the
    logged one, normalised and clamped as `imitation_loss` does (scalar)."""
    clip = policy.config.action_clip
    target = policy.normalise_actions(batch.actions[:, 0]).clamp(-clip, clip)
    return (u.actions_n[:, 0] - target).pow(2).sum(-1).mean()


def split_item(item) -> tuple[Batch, object | None]:
    """A source's item -> (Batch, its logged scenes or None): a `LoggedBatch` carries scenes."""
    scenes = getattr(item, "scenes", None)
    return (item.batch, scenes) if scenes is not None else (item, None)


def check_world(method: str, world: str) -> None:
    """Refuse (ValueError, one line) a world the method does not train through (`WORLD_METHOD`)."""
    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}; one of {', '.join(WORLDS)}")
    want = WORLD_METHOD.get(world)
    if want is not None and method != want:
        raise ValueError(f"the {world} world trains {want} only, not {method}")


def world_fm_variant(method: str, world: str) -> str:
    """The forward-model variant a method learns through in a world: the warped DFM-KM predicts with a
    dfm-km model; every other world takes the method's own (in warped-logged only its normaliser, which
    becomes the policy's, is used)."""
    return "dfm-km" if world == "warped-dfm-km" else FM_VARIANT[method]


def warped_world_unroll(method: str, policy: PolicyNet, fm: ForwardModel, batch: Batch, T: int,
                        z: torch.Tensor | None, scenes, world: str) -> Unroll:
    """cfm-km-pl through a warped world (module docstring): the T reference-pose frames of the batch -
    the frozen DFM-KM's at latents z (B, T, nz; None: zeros), or the log's (scenes, warped-logged) -
    resampled step by step to the policy's KM states (`ppuu.train.warped_world.warped_unroll`)."""
    check_world(method, world)
    if world == "warped-logged":
        if scenes is None:
            raise ValueError("the warped-logged world needs the batch's logged scenes (a LoggedWorldSource)")
        ref = logged_reference(scenes, batch, T)
    else:
        ref = dfm_km_reference(fm, batch, T, z)
    return warped_unroll(policy, batch, ref, T)


def policy_unroll(method: str, policy: PolicyNet, fm: ForwardModel, batch: Batch, T: int,
                  z: torch.Tensor | None, scenes=None, world: str = "model") -> Unroll:
    """Unroll the policy for T steps from the batch's context (module docstring).  z (B, T, nz) latent of
    the forward model, None for zeros; scenes: the logged world of dfm-km-pl (`logged_unroll`) or the log
    of warped-logged, or None for the forward model; world: `PolicyTrainConfig.world` (only the warped
    worlds change the path; "logged" follows from the scenes).  Differentiable w.r.t. the policy's
    parameters."""
    if world in WARPED_WORLDS:
        return warped_world_unroll(method, policy, fm, batch, T, z, scenes, world)
    if scenes is not None:
        if method != "dfm-km-pl":
            raise ValueError(f"{method} cannot unroll through the logged world (dfm-km-pl only)")
        return logged_unroll(policy, batch, scenes, T)
    ctx_i, ctx_s, ego = batch.context_images, batch.context_states, batch.ego_images
    b = ctx_i.shape[0]
    nc = policy.config.n_cond
    clip = policy.config.action_clip
    acts_n, acts, images, states = [], [], [], []
    if method == "dfm-km-pl":
        with torch.no_grad():
            r = fm.unroll(ctx_i, horizon=T, z="zero" if z is None else z)
            frames = r.images
        last = ctx_s[:, -1]
        ref = kinematics.rollout(last, torch.zeros(b, T, 2, dtype=last.dtype, device=last.device))
        all_inputs = policy.inputs(with_ego(torch.cat([ctx_i[:, -nc:], frames], 1), ego))
        win_s, s = ctx_s[:, -nc:], last
        for t in range(T):
            a_n = policy.from_inputs(all_inputs[:, t:t + nc], win_s)
            a = policy.clamp_and_denormalise(a_n)
            s = kinematics.step(s, a)
            win_s = torch.cat([win_s[:, 1:], s[:, None]], dim=1)
            acts_n.append(a_n)
            acts.append(a)
            states.append(s)
        a_n = torch.stack(acts_n, 1)
        return Unroll(a_n, a_n.clamp(-clip, clip), torch.stack(acts, 1), frames, torch.stack(states, 1), ref)
    pwin = PolicyWindow(policy, with_ego(ctx_i, ego))
    window = fm.window(ctx_i, ctx_s)
    for t in range(T):
        a_n = policy.from_inputs(pwin.inputs, window.states)
        a = policy.clamp_and_denormalise(a_n)
        cond = a if method == "cfm-pl" else kinematics.step(window.last_state, a)
        out = fm.step(window, cond, None if z is None else z[:, t])
        window = out.window
        acts_n.append(a_n)
        acts.append(a)
        images.append(out.image)
        states.append(out.state)
        if t + 1 < T:
            pwin.push(torch.cat([out.image, ego], dim=1))
    a_n = torch.stack(acts_n, 1)
    return Unroll(a_n, a_n.clamp(-clip, clip), torch.stack(acts, 1), torch.stack(images, 1),
                  torch.stack(states, 1), None)


def ppuu_step_costs(images: torch.Tensor, states: torch.Tensor, car_sizes: torch.Tensor) -> dict:
    """PPUU proximity / lane / off-road (B, T) of predicted frames (B, T, 3, H, W) around ego states
    (B, T, 5); the speed sizing the proximity mask is detached."""
    c = ppuu_cost(images, car_sizes[:, 0:1], car_sizes[:, 1:2], states[..., 4].detach())
    return c


def clip_penalty(u: Unroll) -> torch.Tensor:
    """mean(relu(|a_n| - clip)^2): how far the raw outputs leave the clamp (scalar)."""
    return ((u.actions_n - u.executed_n) ** 2).mean()


def method_cost(method: str, u: Unroll, batch: Batch, cfg: PolicyTrainConfig) -> dict[str, torch.Tensor]:
    """The task cost of an unroll (no regulariser, no clip penalty): 'cost' (scalar, batch mean) and its
    terms (scalars)."""
    if method == "dfm-km-pl":
        sizes = batch.car_sizes
        terms = km_cost(u.states, u.ref_states, u.images, sizes[:, 0], sizes[:, 1], u.executed_n, cfg.km_cost)
        out = {k: v.mean() for k, v in terms.items()}
        out["cost"] = out.pop("total")
        return out
    c = ppuu_step_costs(u.images, u.states, batch.car_sizes)
    disc = _discount(u.images.shape[1], cfg.gamma, u.images)
    terms = {k: (v * disc).sum(1).mean() for k, v in c.items()}
    terms["cost"] = terms["proximity"] + cfg.lambda_lane * terms["lane"] + \
        cfg.offroad_weight(method) * terms["offroad"]
    return terms


# ------------------------------------------------------------------------------------------------
# Uncertainty regulariser


U_TERMS = ("images", "costs", "states")


def dropout_variances(method: str, fm: ForwardModel, batch: Batch, actions: torch.Tensor,
                      z: torch.Tensor | None, n_models: int,
                      cfg: PolicyTrainConfig) -> dict[str, torch.Tensor]:
    """Per-sample, per-step variances (B, T) across n_models MC-dropout unrolls of the same raw actions
    (B, T, 2) and latents: 'images' (pixel mean), 'costs' (p + l_l lane + l_o off) and, CFM, 'states'."""
    b, T = actions.shape[:2]
    rep = lambda t: t.repeat_interleave(n_models, 0)  # noqa: E731
    kw = {"actions": rep(actions)} if method == "cfm-pl" else {
        "km_states": kinematics.rollout(rep(batch.context_states[:, -1]), rep(actions))}
    with fm.mc_dropout():
        r = fm.unroll(rep(batch.context_images), rep(batch.context_states), z="zero" if z is None else rep(z),
                      **kw)
    imgs = r.images.view(b, n_models, T, -1)
    out = {"images": imgs.var(1).mean(-1)}
    c = ppuu_step_costs(r.images, r.states, rep(batch.car_sizes))
    comb = c["proximity"] + cfg.lambda_lane * c["lane"] + cfg.offroad_weight(method) * c["offroad"]
    out["costs"] = comb.view(b, n_models, T).var(1)
    if method == "cfm-pl":
        zs = fm.normalise_states(r.states).view(b, n_models, T, -1)
        out["states"] = zs.var(1).mean(-1)
    return out


def uncertainty_cost(var: dict[str, torch.Tensor], stats: dict[str, torch.Tensor],
                     hinge: float) -> torch.Tensor:
    """sum over terms of mean(relu((var - mu_t) / sigma_t - hinge)); stats[term] = (2, T) mean, std."""
    total = 0.0
    for k, v in var.items():
        mu, sd = stats[k][0, : v.shape[1]], stats[k][1, : v.shape[1]]
        total = total + torch.relu((v - mu) / (sd + 1e-8) - hinge).mean()
    return total


@torch.no_grad()
def estimate_uncertainty_stats(method: str, fm: ForwardModel, batches, cfg: PolicyTrainConfig,
                               generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Per-step mean and std (2, T) of each dropout variance under the expert's logged actions."""
    acc: dict[str, list[torch.Tensor]] = {}
    for batch in batches:
        T = cfg.n_pred
        z = None
        if generator is not None:
            z = torch.randn(len(batch), T, fm.config.nz, generator=generator, device=batch.actions.device)
        var = dropout_variances(method, fm, batch, batch.actions[:, :T], z, cfg.n_models, cfg)
        for k, v in var.items():
            acc.setdefault(k, []).append(v)
    out = {}
    for k, vs in acc.items():
        v = torch.cat(vs, 0)
        out[k] = torch.stack([v.mean(0), v.std(0) if v.shape[0] > 1 else torch.zeros_like(v[0])])
    return out


# ------------------------------------------------------------------------------------------------
# Evaluation


@torch.no_grad()
def evaluate_policy(method: str, policy: PolicyNet, fm: ForwardModel, batch, cfg: PolicyTrainConfig,
                    chunk: int = 16) -> dict:
    """Validation metrics (z = 0, no dropout): the task cost and its terms (means over the batch), and the
    mean |normalised action| of the first step.  Deterministic for the same inputs and thread count.
    batch: a Batch, or a `LoggedBatch` (the logged world)."""
    was = policy.training
    policy.eval()
    n = len(batch)
    sums: dict[str, float] = {}
    for i in range(0, n, chunk):
        part = slice(i, i + chunk)
        if getattr(batch, "scenes", None) is not None:
            sub, scenes = split_item(batch.subset(part))
        else:
            sub, scenes = Batch(**{k: v[part] for k, v in batch.__dict__.items()}), None
        u = policy_unroll(method, policy, fm, sub, cfg.n_pred, None, scenes, cfg.world)
        terms = method_cost(method, u, sub, cfg)
        if cfg.anchor_weight > 0:
            terms["anchor"] = anchor_loss(policy, u, sub)
        terms["first_action_abs"] = u.actions_n[:, 0].abs().mean()
        terms["clip_penalty"] = clip_penalty(u)
        terms["speed_change"] = (u.states[:, -1, 4] - sub.context_states[:, -1, 4]).mean()
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(sub)
    policy.train(was)
    out = {k: v / n for k, v in sums.items()}
    out["samples"] = n
    out["horizon"] = cfg.n_pred
    return out


# ------------------------------------------------------------------------------------------------
# The loop


@dataclass(frozen=True)
class PolicyTrainResult:
    """What a policy-training run ended with."""

    steps: int
    """Optimisation steps in total (across resumes)."""
    seconds: float
    """Training wall time [s] across resumes."""
    val: dict
    """Metrics of the last validation (`evaluate_policy`)."""
    model_path: Path
    """The final checkpoint (model.safetensors), or last.safetensors when stopped early by stop_after."""


LOG_HEADER = ["step", "lr", "loss", "cost", "proximity", "lane", "offroad", "uncertainty", "clip",
              "grad_norm", "seconds"]


def imitation_loss(policy: PolicyNet, batch: Batch) -> torch.Tensor:
    """Behaviour cloning: mean squared error between the policy's normalised action on the batch's
    context (its last n_cond frames with the ego footprint, and states) and the logged action of the
    last context frame (`batch.actions[:, 0]`), normalised by the policy's action scale and clamped to
    +-action_clip (what the policy could execute)."""
    nc, clip = policy.config.n_cond, policy.config.action_clip
    frames = with_ego(batch.context_images[:, -nc:], batch.ego_images)
    a_n = policy(frames, batch.context_states[:, -nc:])
    target = policy.normalise_actions(batch.actions[:, 0]).clamp(-clip, clip)
    return (a_n - target).pow(2).sum(-1).mean()


def policy_normaliser(fm: ForwardModel, cfg: PolicyTrainConfig) -> Normaliser:
    """The policy's statistics: the forward model's states, the configured action scale (or the model's)."""
    if not cfg.action_std:
        return fm.normaliser
    return replace(fm.normaliser, action_mean=tuple(cfg.action_mean), action_std=tuple(cfg.action_std))


def _check_fm(method: str, fm: ForwardModel, world: str = "model") -> None:
    want = world_fm_variant(method, world)
    if fm.config.variant != want:
        where = "" if world == "model" else f" in the {world} world"
        raise ValueError(f"{method} learns through a {want} forward model{where}, got a "
                         f"{fm.config.variant} one")


def train_policy(method: str, policy_cfg: PolicyConfig, train_cfg: PolicyTrainConfig, fm: ForwardModel,
                 source: BatchSource, out_dir: str | os.PathLike, *, seed: int = 0,
                 minutes: float | None = None, device: str = "cpu", resume: bool = True,
                 progress: bool = True, provenance: dict | None = None, stop_after: int | None = None,
                 callback: Callable[[int, PolicyNet, bool], dict] | None = None,
                 init: str | os.PathLike | None = None) -> PolicyTrainResult:
    """Train one policy into `out_dir` (module docstring); resumes from out_dir's last checkpoint.

    fm: the frozen forward model of the method's variant (its normaliser becomes the policy's).
    stop_after: end this invocation after that many steps, at a checkpoint (a resume continues).
    callback(step, policy, final) -> extra metrics, called at each validation, final=True at the last
    (e.g. `cosim.learn.closed_loop.ClosedLoopValidator`: a closed-loop success rate measured in the
    co-simulation; ppuu never imports it).  Its metrics go to val.csv's extra column and the checkpoint's
    provenance; it must not change the policy.
    init: a policy checkpoint (the same architecture) a fresh run starts from instead of random weights
    (a warm start; recorded in the run's settings, so a resume must name the same one).
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; one of {', '.join(METHODS)}")
    check_world(method, train_cfg.world)
    _check_fm(method, fm, train_cfg.world)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fm = fm.to(device).eval()
    for p in fm.parameters():
        p.requires_grad_(False)
    # The regulariser weighs MPUR steps only: an imitation-only run (cloning, DAgger) needs no statistics.
    # A warped world is no dropout model of the actions: nothing for it to penalise.
    use_u = (method != "dfm-km-pl" and train_cfg.world not in WARPED_WORLDS and train_cfg.u_reg > 0
             and train_cfg.imitation_steps < train_cfg.steps)
    run_info = {"method": method, "policy": policy_cfg.to_dict(), "train": train_cfg.to_dict(), "seed": seed,
                "minutes": minutes, "data": source.description, "fm": (provenance or {}).get("fm")}
    if init is not None:
        meta = checkpoints.read_meta(init)
        run_info["init"] = {"path": str(init), "weights_sha256": meta["weights_sha256"]}
    run_info = json.loads(json.dumps(run_info))
    state_path = out / "train_state"
    torch.manual_seed(step_seed(seed, -1))
    policy = PolicyNet(policy_cfg, policy_normaliser(fm, train_cfg)).to(device)
    opt = torch.optim.Adam(policy.parameters(), lr=train_cfg.lr)
    step, elapsed, decayed, last_val, u_stats = 0, 0.0, False, None, None
    if resume and checkpoints.paths(state_path)[1].exists():
        tensors, meta = checkpoints.load(state_path, kind=STATE_KIND, device=device)
        if meta["config"] != run_info:
            raise checkpoints.CheckpointError(
                f"{checkpoints.paths(state_path)[1]}: {out} holds a run with other settings (method, "
                f"model, schedule, seed, budget, data or forward model); use another --out")
        policy.load_state_dict(load_policy(out / "last", device=device).state_dict())
        opt_t = {k.removeprefix("opt."): v for k, v in tensors.items() if k.startswith("opt.")}
        restore_optimizer(opt, opt_t, meta["param_groups"])
        u_stats = {k.removeprefix("u."): v for k, v in tensors.items() if k.startswith("u.")} or None
        step, elapsed, decayed, last_val = meta["step"], meta["seconds"], meta["decayed"], meta.get("val")
        prepare_logs(out, step)
    else:
        if init is not None:
            start = load_policy(init, device=device)
            if start.config != policy_cfg:
                raise checkpoints.CheckpointError(f"{init}: a policy of another architecture than the "
                                                  f"run's ({start.config} vs {policy_cfg})")
            policy.load_state_dict(start.state_dict())
        prepare_logs(out, None)
    T = train_cfg.n_pred
    val_batch = source.val_batch(train_cfg.val_samples, policy_cfg.n_cond, T).to(device)
    logged = getattr(val_batch, "scenes", None) is not None
    if (train_cfg.world in LOGGED_WORLDS) != logged:
        raise ValueError(f"world {train_cfg.world!r} does not match the source "
                         f"{source.description.get('source')!r} (a LoggedWorldSource is a logged world)")
    if use_u and u_stats is None:
        # Statistics of the dropout variances under expert actions (PPUU estimates them before training),
        # on training batches of their own seed stream.
        t0 = time.perf_counter()
        it = source.train_batches(0, train_cfg.batch_size, policy_cfg.n_cond, T)
        stat_batches = [next(it).to(device) for _ in range(train_cfg.u_stats_batches)]
        close = getattr(it, "close", None)
        if close is not None:
            close()
        torch.manual_seed(step_seed(seed, -2))
        u_stats = estimate_uncertainty_stats(method, fm, stat_batches, train_cfg,
                                             torch.Generator(device=device).manual_seed(step_seed(seed, -3)))
        elapsed += time.perf_counter() - t0
    budget = None if minutes is None else minutes * 60.0

    def set_lr():
        nonlocal decayed
        if not decayed and (step >= train_cfg.lr_decay_at * train_cfg.steps or
                            (budget is not None and elapsed >= train_cfg.lr_decay_at * budget)):
            decayed = True
        for g in opt.param_groups:
            g["lr"] = train_cfg.lr * (train_cfg.lr_decay if decayed else 1.0)

    val_header = ["step", "cost", "proximity", "lane", "offroad", "first_action_abs", "speed_change", "extra"]

    def validate_and_save(final: bool) -> dict:
        metrics = evaluate_policy(method, policy, fm, val_batch, train_cfg)
        if callback is not None:
            metrics.update(callback(step, policy, final))
        csv_append(out / "val.csv", val_header,
                    [step] + [f"{metrics.get(k, math.nan):.6g}" for k in val_header[1:-1]] +
                    [json.dumps({k: v for k, v in metrics.items() if k not in val_header})])
        info = {**(provenance or {}), "run": run_info, "steps": step, "training_seconds": round(elapsed, 1),
                "device": str(device), "val": metrics}
        save_policy(out / "last", policy, provenance=info)
        opt_t, groups = optimizer_tensors(opt)
        tensors = {f"opt.{k}": v for k, v in opt_t.items()}
        tensors.update({f"u.{k}": v for k, v in (u_stats or {}).items()})
        checkpoints.save(state_path, tensors, kind=STATE_KIND, config=run_info,
                         extra={"step": step, "seconds": elapsed, "decayed": decayed, "param_groups": groups,
                                "val": metrics})
        if final:
            save_policy(out / "model", policy, provenance=info)
        return metrics

    bar = tqdm(total=train_cfg.steps, initial=step, disable=not progress, mininterval=5.0, desc=method)
    policy.train()
    batches = source.train_batches(step, train_cfg.batch_size, policy_cfg.n_cond, T)
    first_step, reason = step, None
    while step < train_cfg.steps:
        reason = stop_reason(step, first_step, stop_after, elapsed, budget)
        if reason is not None:
            break
        set_lr()
        t0 = time.perf_counter()
        s = step_seed(seed, step)
        torch.manual_seed(s)  # dropout of the regulariser
        gen = torch.Generator(device=device).manual_seed(s)
        batch, scenes = split_item(next(batches).to(device))
        z = torch.randn(len(batch), T, fm.config.nz, generator=gen, device=device)
        unc = torch.zeros(())
        if step < train_cfg.imitation_steps:
            loss = imitation_loss(policy, batch)
            nan = torch.tensor(math.nan)
            terms, clip = {"cost": nan, "proximity": nan, "lane": nan, "offroad": nan}, nan
        else:
            u = policy_unroll(method, policy, fm, batch, T, z, scenes, train_cfg.world)
            terms = method_cost(method, u, batch, train_cfg)
            clip = clip_penalty(u)
            loss = terms["cost"] + train_cfg.clip_weight * clip
            if train_cfg.anchor_weight > 0:
                loss = loss + train_cfg.anchor_weight * anchor_loss(policy, u, batch)
            if use_u:
                var = dropout_variances(method, fm, batch, u.actions, z, train_cfg.n_models, train_cfg)
                unc = uncertainty_cost(var, u_stats, train_cfg.u_hinge)
                loss = loss + train_cfg.u_reg * unc
        opt.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
            grad_norm = float(torch.nn.utils.clip_grad_norm_(policy.parameters(), train_cfg.grad_clip))
            opt.step()
        else:  # counted in the log instead of stepping (as the forward models' loop)
            grad_norm = float("nan")
        elapsed += time.perf_counter() - t0
        vals = [float(v.detach()) for v in (loss, terms["cost"], terms["proximity"], terms["lane"],
                                            terms["offroad"], unc, clip)]
        csv_append(out / "log.csv", LOG_HEADER, [step, f"{opt.param_groups[0]['lr']:.3g}"] +
                    [f"{v:.6g}" for v in vals] + [f"{grad_norm:.4g}", f"{elapsed:.2f}"])
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{vals[0]:.4g}")
        if step % train_cfg.val_every == 0 and step < train_cfg.steps:
            t1 = time.perf_counter()
            last_val = validate_and_save(final=False)
            elapsed += time.perf_counter() - t1
    bar.close()
    last_val = end_run(batches, out, reason, validate_and_save,
                       {"method": method, "steps": step, "training_seconds": round(elapsed, 1)})
    final = "last" if reason == "paused" else "model"
    return PolicyTrainResult(step, elapsed, last_val, checkpoints.paths(out / final)[0])


def check_metrics(method: str, policy: PolicyNet, fm: ForwardModel, batch: Batch, cfg) -> dict:
    """The metrics recorded for a shipped checkpoint: `evaluate_policy` on the check batch
    (ppuu.control.policy.load_check_batch) plus the policy's raw (clamped, un-normalised) first actions.
    The check batch carries no log: a warped-logged policy is checked in its forward model's world, as a
    logged-world dfm-km-pl is."""
    if getattr(batch, "scenes", None) is None and cfg.world == "warped-logged":
        cfg = replace(cfg, world="model")
    m = evaluate_policy(method, policy, fm, batch, cfg)
    frames = with_ego(batch.context_images, batch.ego_images)
    a = policy.act(frames, batch.context_states)
    m["first_actions"] = [[round(float(v), 7) for v in row] for row in a]
    return m
