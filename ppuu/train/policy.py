"""The policy-training loop: `train_policy` learns one policy through a frozen forward model into a run
directory (the methods, their unrolls and costs: ppuu.train.mpur; the settings and presets:
ppuu.train.policy_config); `check_metrics` records a shipped checkpoint's metrics.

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
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from tqdm import tqdm

from ppuu import checkpoints
from ppuu.batch import Batch, Normaliser, with_ego
from ppuu.models import ForwardModel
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
from ppuu.train.mpur import (
    anchor_loss,
    clip_penalty,
    dropout_variances,
    estimate_uncertainty_stats,
    evaluate_policy,
    imitation_loss,
    method_cost,
    policy_unroll,
    split_item,
    uncertainty_cost,
)
from ppuu.train.policy_config import (
    LOGGED_WORLDS,
    METHODS,
    WARPED_WORLDS,
    PolicyTrainConfig,
    check_world,
    world_fm_variant,
)

STATE_KIND = "policy-train-state"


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
