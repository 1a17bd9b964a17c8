"""Timings of the forward models (JSON): one step and a 30-step rollout at batch 1 and 150, and a
training step at each preset's batch size.  Weights are random; the timings do not depend on them.

Each figure is the median wall time [ms] of `repeats` calls after one warm-up call (one call for those
that take seconds), with the thread count fixed; run it on an otherwise idle machine for figures worth
comparing (`other_cpu_s` reports the CPU time other processes used meanwhile, when /proc is readable).
"""

from __future__ import annotations

import os
import statistics
import time

import torch

from ppuu.models import ForwardModel, model_config, train_config
from ppuu.train.forward import losses
from ppuu.train.synthetic import NORMALISER, synthetic_batch


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return round(statistics.median(times), 2)


def _machine_cpu_s() -> float | None:
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()[1:]
        ticks = sum(int(p) for p in parts[:3]) + sum(int(p) for p in parts[5:8])
        return ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError):
        return None


def _inputs(model: ForwardModel, b: int, T: int):
    batch = synthetic_batch(min(b, 8), model.config.n_cond, T, torch.Generator().manual_seed(0),
                            "reference" if model.config.variant == "dfm-km" else "actual")
    rep = -(-b // len(batch))

    def grow(t):
        return t.repeat(rep, *([1] * (t.dim() - 1)))[:b].contiguous()

    return (grow(batch.context_images), grow(batch.context_states), grow(batch.actions),
            grow(batch.target_states))


def _bench_batch(model: ForwardModel, b: int, horizon: int, repeats: int, device: str) -> dict:
    """No-grad step and rollout at batch b, and (CFM, CFM-KM) the rollout with a backward to the actions."""
    variant = model.config.variant
    ci, cs, act, km = (t.to(device) for t in _inputs(model, b, horizon))
    cond = {"cfm": {"actions": act}, "cfm-km": {"km_states": km}}.get(variant, {"horizon": horizon})
    cond1 = {k: (v[:, :1] if k != "horizon" else 1) for k, v in cond.items()}
    reps = 1 if b >= 64 and model.config.nfeature >= 256 else repeats
    res = {}
    with torch.no_grad():
        res[f"step_b{b}_ms"] = _median_ms(lambda: model.unroll(ci, cs, **cond1), reps)
        res[f"rollout{horizon}_b{b}_ms"] = _median_ms(lambda: model.unroll(ci, cs, **cond), reps)
    if variant != "dfm-km" and b == 1:
        # The MPC case (one ego); at b150 the paper preset's autograd graph of 30 steps needs ~10 GB.
        a = act.clone().requires_grad_(True)

        def fwd_bwd():
            model.unroll(ci, cs, actions=a).images[:, :, 1].mean().backward()

        res[f"rollout{horizon}_b{b}_grad_to_actions_ms"] = _median_ms(fwd_bwd, reps)
    return res


def _bench_train(preset: str, variant: str, repeats: int, quick: bool, device: str) -> dict:
    """One training step (forward + backward + clip + Adam) at the preset's batch size and n_pred."""
    tcfg = train_config(preset)
    bsz = min(tcfg.batch_size, 2) if quick else tcfg.batch_size
    npred = min(tcfg.n_pred, 3) if quick else tcfg.n_pred
    torch.manual_seed(0)
    model = ForwardModel(model_config(preset, variant), NORMALISER).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    tb = synthetic_batch(bsz, model.config.n_cond, npred, torch.Generator().manual_seed(1),
                         "reference" if variant == "dfm-km" else "actual").to(device)

    def train_step(latent: bool):
        gen = torch.Generator(device=device).manual_seed(0)
        parts = losses(model, tb, latent, tcfg.beta, gen)
        opt.zero_grad(set_to_none=True)
        parts["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
        opt.step()

    reps = 1 if preset == "paper" else repeats
    return {"train_batch_size": bsz, "train_n_pred": npred,
            "train_step_deterministic_ms": _median_ms(lambda: train_step(False), reps),
            "train_step_latent_ms": _median_ms(lambda: train_step(True), reps)}


def bench_forward_models(presets=("cpu", "paper"), variants=("cfm-km", "dfm-km"), batches=(1, 150),
                         horizon: int = 30, repeats: int = 5, threads: int = 1, quick: bool = False,
                         device: str = "cpu") -> dict:
    """-> {"results": {preset: {variant: {...timings [ms]...}}}} plus the settings.  quick: batch <= 2,
    horizon 3, one repeat (a smoke run of a few seconds)."""
    torch.set_num_threads(threads)
    if quick:
        batches, horizon, repeats = tuple(min(b, 2) for b in batches), 3, 1
    out: dict = {"threads": threads, "horizon": horizon, "repeats": repeats, "device": device,
                 "torch": torch.__version__, "quick": quick, "results": {}}
    cpu0, wall0 = _machine_cpu_s(), time.perf_counter()
    for preset in presets:
        for variant in variants:
            torch.manual_seed(0)
            model = ForwardModel(model_config(preset, variant), NORMALISER).to(device).eval()
            counts = model.parameter_counts()
            res: dict = {"parameters": counts["total"], "parameters_inference": counts["inference"]}
            for b in batches:
                res.update(_bench_batch(model, b, horizon, repeats, device))
            res.update(_bench_train(preset, variant, repeats, quick, device))
            out["results"].setdefault(preset, {})[variant] = res
    cpu1, wall = _machine_cpu_s(), time.perf_counter() - wall0
    out["wall_s"] = round(wall, 1)
    if cpu0 is not None and cpu1 is not None:
        # All CPU time on the machine minus at most our own threads' share: a contention indicator.
        out["machine_cpu_s"] = round(cpu1 - cpu0, 1)
        out["other_cpu_s_at_least"] = round(max(0.0, (cpu1 - cpu0) - threads * wall), 1)
    return out
