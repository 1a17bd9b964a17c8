"""What a step of policy learning minimises (MPUR, reference digest §5: back-propagation through frozen
models), three methods: the unrolls, their costs, the uncertainty regulariser, the imitation loss and the
validation metrics.  The loop that minimises them is ppuu.train.policy; the settings (methods, worlds,
presets) are ppuu.train.policy_config's.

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
"""

from __future__ import annotations

from dataclasses import replace

import torch

from ppuu import kinematics
from ppuu.batch import Batch, with_ego
from ppuu.costs import km_cost, ppuu_cost
from ppuu.models import ForwardModel
from ppuu.models.policy import PolicyNet
from ppuu.train.policy_config import WARPED_WORLDS, PolicyTrainConfig, check_world
from ppuu.train.unroll import PolicyWindow, Unroll, kinematic_unroll
from ppuu.train.warped_world import dfm_km_reference, logged_reference, warped_unroll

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


def split_item(item) -> tuple[Batch, object | None]:
    """A source's item -> (Batch, its logged scenes or None): a `LoggedBatch` carries scenes."""
    scenes = getattr(item, "scenes", None)
    return (item.batch, scenes) if scenes is not None else (item, None)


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
            sub, scenes = batch.subset(part), None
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
