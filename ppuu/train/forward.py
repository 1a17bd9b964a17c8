"""Training loop of the forward models: deterministic phase, then the latent phase (reference §3).

Schedule (TrainConfig): `deterministic_steps` with z = 0 and no posterior, then `latent_steps` with the
posterior, z-dropout and the KL weighted by beta, warm-started from the deterministic weights (one run,
one optimiser, as the reference's warm start).  With a time budget (`minutes`) the switch happens at the
earlier of deterministic_steps and (1 - minutes_latent_fraction) of the budget, and training stops at the
budget.  Loss: mean-pixel image MSE over the autoregressive unroll (+ MSE of the z-scored states, CFM
only) (+ beta KL).  Adam, gradient-norm clipping.

Determinism and resume: the batch, the latent noise and dropout of step k are drawn from seeds derived
from (seed, k) alone, so a run killed and resumed from its last checkpoint repeats exactly what the
uninterrupted run does from there.  Output directory:

* ``last.safetensors/json``: the model at the last validation (a forward-model checkpoint);
* ``train_state.safetensors/json``: optimiser moments and counters (resume);
* ``model.safetensors/json``: the final model, with provenance and validation metrics;
* ``log.csv`` (per step), ``val.csv`` (per validation: image MSE per horizon step, vehicle channel,
  copy-last-frame, state error for CFM), ``strip.png`` (predicted vs true frames).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from tqdm import tqdm

from ppuu import checkpoints
from ppuu.batch import Batch, Normaliser
from ppuu.models import ForwardModel, ForwardModelConfig, TrainConfig, load_forward_model, save_forward_model
from ppuu.raster_spec import CH_VEHICLES
from ppuu.train.common import (
    FlagError,
    csv_append,
    end_run,
    optimizer_tensors,
    prepare_logs,
    restore_optimizer,
    step_seed,
    stop_reason,
)
from ppuu.train.synthetic import NORMALISER, synthetic_batch

STATE_KIND = "train-state"


class BatchSource(Protocol):
    """Where training and validation batches come from (the dataset, or synthetic scenes)."""

    normaliser: Normaliser
    description: dict

    def train_batches(self, start_step: int, batch_size: int, n_cond: int, n_pred: int,
                      priors: bool = False) -> Iterator[Batch]:
        """The batches of training steps start_step, start_step + 1, ...: batch k is a deterministic
        function of the source's seed and k alone (so a resumed run sees the batches it would have).
        priors: with the constant-velocity prediction of the targets (`Batch.prior_images`)."""

    def val_batch(self, n: int, n_cond: int, n_pred: int, priors: bool = False) -> Batch:
        """The fixed validation batch (the same on every call)."""


def target_frames_for(variant: str) -> str:
    """Which target frames a variant trains on: DFM-KM's follow the zero-action reference trajectory."""
    return "reference" if variant == "dfm-km" else "actual"


class SyntheticSource:
    """`synthetic_batch` scenes; with overfit=True every training step gets the same batch."""

    normaliser = NORMALISER

    def __init__(self, seed: int = 0, target_frames: str = "actual", overfit: bool = False):
        self.seed = seed
        self.target_frames = target_frames
        self.overfit = overfit
        self.description = {"source": "synthetic", "seed": seed, "target_frames": target_frames,
                            "overfit": overfit}

    def train_batch(self, step: int, batch_size: int, n_cond: int, n_pred: int) -> Batch:
        g = torch.Generator().manual_seed(step_seed(self.seed, 0 if self.overfit else step))
        return synthetic_batch(batch_size, n_cond, n_pred, g, self.target_frames)

    def train_batches(self, start_step: int, batch_size: int, n_cond: int, n_pred: int,
                      priors: bool = False) -> Iterator[Batch]:
        _no_synthetic_priors(priors)
        step = start_step
        while True:
            yield self.train_batch(step, batch_size, n_cond, n_pred)
            step += 1

    def val_batch(self, n: int, n_cond: int, n_pred: int, priors: bool = False) -> Batch:
        _no_synthetic_priors(priors)
        g = torch.Generator().manual_seed(step_seed(self.seed, 0) if self.overfit else self.seed + 999_983)
        return synthetic_batch(n, n_cond, n_pred, g, self.target_frames)


class DatasetSource:
    """Batches from a dataset directory (ppuu.dataset): training batches from the train split through
    its prefetching loader (batch k seeded by step_seed(seed, k)), the fixed validation batch from the
    val split.  DFM-KM's targets are rendered around the reference trajectory (`target_frames_for`)."""

    def __init__(self, root: str | os.PathLike, target_frames: str, seed: int = 0, val_seed: int = 0,
                 max_drift: float | None = None, weighting: str = "episode"):
        from ppuu.dataset import open_dataset
        from ppuu.dataset_store import WEIGHTINGS

        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        self.dataset = open_dataset(root)
        self.max_drift, self.weighting = max_drift, weighting
        self.normaliser = self.dataset.normaliser
        self.seed = seed
        self.val_seed = val_seed
        self.target_frames = target_frames
        # A boxes-only build (make_dataset.py episodes --no-frames) renders every frame on the fly; the
        # renders equal the stored frames of a full build, so a run is the same either way.
        self.images = "stored" if self.dataset.frames is not None else "rendered"
        man = self.dataset.manifest
        self.description = {"source": "dataset", "root": str(Path(root).resolve()), "seed": seed,
                            "val_seed": val_seed, "target_frames": target_frames,
                            "slots": list(man.get("slots", [])), "code_version": man.get("code_version"),
                            "episodes": len(self.dataset)}
        # Only when set: a run's settings (and so its resume check) stay what they were before these existed.
        if max_drift is not None:
            self.description["max_drift"] = max_drift
        if weighting != "episode":
            self.description["weighting"] = weighting

    def train_batches(self, start_step: int, batch_size: int, n_cond: int, n_pred: int,
                      priors: bool = False) -> Iterator[Batch]:
        loader = self.dataset.loader("train", batch_size, n_cond, n_pred, target_frames=self.target_frames,
                                     images=self.images, seed_of_step=lambda k: step_seed(self.seed, k),
                                     start_step=start_step, max_drift=self.max_drift,
                                     weighting=self.weighting, priors=priors)
        with loader:
            yield from loader

    def val_batch(self, n: int, n_cond: int, n_pred: int, priors: bool = False) -> Batch:
        return self.dataset.fixed_batch("val", n, self.val_seed, n_cond, n_pred, self.target_frames,
                                        self.images, priors=priors)


def open_dataset_source(root: str | os.PathLike, target_frames: str, seed: int,
                        max_drift: float | None = None, weighting: str = "episode") -> DatasetSource:
    """`DatasetSource` for the training scripts' --data flag; an unusable directory is a `FlagError`."""
    if not (Path(root) / "manifest.json").is_file():
        raise FlagError(f"--data {root}: no manifest.json (build the dataset with "
                        f"`scripts/make_dataset.py episodes`)")
    try:
        return DatasetSource(root, target_frames, seed=seed, max_drift=max_drift, weighting=weighting)
    except (OSError, ValueError) as exc:
        raise FlagError(f"--data {root}: {exc}") from exc


def _conditions(model: ForwardModel, batch: Batch, horizon: int) -> dict:
    v = model.config.variant
    if v == "cfm":
        return {"actions": batch.actions[:, :horizon]}
    if v == "cfm-km":
        # The logged target states are the KM's states of the logged actions (Batch contract).
        return {"km_states": batch.target_states[:, :horizon]}
    if model.config.uses_priors:
        if batch.prior_images is None:
            raise ValueError(f"dfm-km with prior {model.config.prior!r}: the batch has no prior_images")
        return {"horizon": horizon, "priors": batch.prior_images[:, :horizon]}
    return {"horizon": horizon}


def _no_synthetic_priors(priors: bool) -> None:
    if priors:
        raise FlagError("synthetic scenes have no constant-velocity prior frames: train a model with "
                        "prior 'constant-velocity' on --data")


def losses(model: ForwardModel, batch: Batch, latent: bool, beta: float,
           generator: torch.Generator | None = None, vehicle_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """Training losses of one batch: 'loss' (to minimise), 'image', 'state' (CFM), 'kl' (latent phase).
    vehicle_weight: `TrainConfig.vehicle_weight` ('image' is then the channel-weighted mean)."""
    T = batch.target_images.shape[1]
    r = model.unroll(batch.context_images, batch.context_states, **_conditions(model, batch, T),
                     targets=batch.target_images if latent else None, generator=generator)
    sq = (r.images - batch.target_images) ** 2  # (B, T, C, H, W)
    if vehicle_weight == 1.0:
        out = {"image": torch.mean(sq)}  # the reference's loss, bit for bit
    else:
        w = torch.ones(sq.shape[2], dtype=sq.dtype, device=sq.device)
        w[CH_VEHICLES] = vehicle_weight
        out = {"image": (sq.mean((0, 1, 3, 4)) * w).sum() / w.sum()}
    loss = out["image"]
    if model.config.predicts_states:
        err = model.normalise_states(r.states) - model.normalise_states(batch.target_states)
        out["state"] = torch.mean(err**2)
        loss = loss + out["state"]
    if latent:
        out["kl"] = r.kl.mean()
        loss = loss + beta * out["kl"]
    out["loss"] = loss
    return out


@torch.no_grad()
def evaluate(model: ForwardModel, batch: Batch, horizon: int | None = None, chunk: int = 16) -> dict:
    """Validation metrics of a deterministic unroll (z = 0, eval mode) over `horizon` target frames.

    -> per-step lists (horizon entries): image_mse (all channels), vehicle_mse (the vehicle channel),
    copy_last_vehicle_mse (the last context frame as prediction), and for CFM position_error_m (mean
    Euclidean error of the predicted rear-centre [m]); plus their means over the horizon.
    """
    was_training = model.training
    model.eval()
    T = horizon or batch.target_images.shape[1]
    names = ("image_mse", "vehicle_mse", "copy_last_vehicle_mse")
    sums = {k: torch.zeros(T, dtype=torch.float64) for k in names}
    if model.config.predicts_states:
        sums["position_error_m"] = torch.zeros(T, dtype=torch.float64)
    if batch.prior_images is not None:  # the prior alone (constant velocity) as the prediction
        sums["prior_vehicle_mse"] = torch.zeros(T, dtype=torch.float64)
    n = len(batch)
    device = next(model.parameters()).device
    for i in range(0, n, chunk):
        sub = batch.subset(slice(i, i + chunk)).to(device)
        r = model.unroll(sub.context_images, sub.context_states, **_conditions(model, sub, T))
        tgt = sub.target_images[:, :T]
        err = (r.images - tgt) ** 2
        sums["image_mse"] += err.mean((2, 3, 4)).sum(0).double().cpu()
        sums["vehicle_mse"] += err[:, :, CH_VEHICLES].mean((2, 3)).sum(0).double().cpu()
        last = sub.context_images[:, -1:, CH_VEHICLES]
        copy_err = (last - tgt[:, :, CH_VEHICLES]) ** 2
        sums["copy_last_vehicle_mse"] += copy_err.mean((2, 3)).sum(0).double().cpu()
        if "prior_vehicle_mse" in sums:
            prior_err = (sub.prior_images[:, :T, CH_VEHICLES] - tgt[:, :, CH_VEHICLES]) ** 2
            sums["prior_vehicle_mse"] += prior_err.mean((2, 3)).sum(0).double().cpu()
        if "position_error_m" in sums:
            d = torch.linalg.vector_norm(r.states[..., :2] - sub.target_states[:, :T, :2], dim=-1)
            sums["position_error_m"] += d.sum(0).double().cpu()
    model.train(was_training)
    out: dict = {}
    for k, v in sums.items():
        per = (v / n).tolist()
        out[k] = per
        out[k + "_mean"] = float(np.mean(per))
    out["samples"] = n
    out["horizon"] = T
    return out


def strip_image(model: ForwardModel, batch: Batch, steps=(0, 4, 9, 19, 29), samples: int = 3,
                scale: int = 2) -> np.ndarray:
    """An RGB strip (H, W, 3) uint8: per sample, the last context frame, then true (top) and predicted
    (bottom) frames at the given horizon steps (channels shown as R lanes, G vehicles, B off-road)."""
    T = batch.target_images.shape[1]
    steps = [s for s in steps if s < T]
    k = min(samples, len(batch))
    sub = batch.subset(slice(0, k)).to(next(model.parameters()).device)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        r = model.unroll(sub.context_images, sub.context_states, **_conditions(model, sub, max(steps) + 1))
    model.train(was_training)
    gap = 2
    rows = []
    for i in range(k):
        top = [sub.context_images[i, -1]] + [sub.target_images[i, s] for s in steps]
        bottom = [torch.zeros_like(top[0])] + [r.images[i, s] for s in steps]
        for line in (top, bottom):
            tiles = []
            for f in line:
                tiles.append(f.permute(1, 2, 0).cpu().numpy())
                tiles.append(np.ones((f.shape[1], gap, 3)))
            rows.append(np.concatenate(tiles, axis=1))
        rows.append(np.ones((gap * 3, rows[-1].shape[1], 3)))
    img = np.concatenate(rows, axis=0)
    img = np.repeat(np.repeat(img, scale, 0), scale, 1)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def _write_strip(path: Path, model: ForwardModel, batch: Batch, steps=(0, 4, 9, 19, 29), samples: int = 3,
                 scale: int = 2) -> None:
    """strip.png: `strip_image` with its captions: the horizon of each column, 'true' / 'predicted' and
    the sample of each pair of rows, the channels' colours, each frame's size and which way is ahead."""
    import imageio.v3 as iio
    from PIL import Image, ImageDraw, ImageFont

    from ppuu.kinematics import DT
    from ppuu.raster_spec import DEFAULT_SPEC

    strip = strip_image(model, batch, steps, samples, scale)
    steps = [s for s in steps if s < batch.target_images.shape[1]]
    h, w, gap = DEFAULT_SPEC.rows * scale, DEFAULT_SPEC.cols * scale, 2 * scale  # strip_image's tiles
    def font(size: int, weight: str = ""):  # DejaVu Sans (matplotlib's copy), else PIL's own
        try:
            import matplotlib

            return ImageFont.truetype(f"{matplotlib.get_data_path()}/fonts/ttf/DejaVuSans{weight}.ttf", size)
        except (ImportError, OSError):
            return ImageFont.load_default(size)

    font, bold, ink = font(11), font(12, "-Bold"), (0, 0, 0)
    title = "true (upper) and predicted (lower) frames"
    size = (f"each {DEFAULT_SPEC.rows} x {DEFAULT_SPEC.cols} px ({DEFAULT_SPEC.length:.0f} x "
            f"{DEFAULT_SPEC.width:.0f} m), ahead up, the ego in the middle")
    left, top, bottom = 78, 44, 40
    width = max(left + strip.shape[1], 6 + bold.getlength(title), 6 + font.getlength(size)) + 6
    img = Image.new("RGB", (int(width), top + strip.shape[0] + bottom), (255, 255, 255))
    img.paste(Image.fromarray(strip), (left, top))
    d = ImageDraw.Draw(img)
    d.text((6, 4), title, font=bold, fill=ink)
    for j, label in enumerate(["context", *(f"+{(s + 1) * DT:.1f} s" for s in steps)]):
        d.text((left + j * (w + gap) + w / 2, top - 4), label, font=font, fill=ink, anchor="md")
    for i in range(min(samples, len(batch))):
        y = top + i * (2 * h + 3 * gap)
        d.text((6, y + h / 2), f"sample {i + 1}", font=bold, fill=ink, anchor="ld")
        d.text((6, y + h / 2 + 2), "true", font=font, fill=ink, anchor="la")
        d.text((6, y + 1.5 * h), "predicted", font=font, fill=ink, anchor="lm")
    y = top + strip.shape[0] + 6
    x = 6
    for name, colour in (("lanes", (255, 0, 0)), ("vehicles", (0, 255, 0)), ("off-road", (0, 0, 255))):
        d.rectangle((x, y, x + 11, y + 11), fill=colour, outline=ink)
        d.text((x + 15, y + 6), name, font=font, fill=ink, anchor="lm")
        x += 22 + d.textlength(name, font=font)
    d.text((6, y + 18), size, font=font, fill=ink)
    iio.imwrite(path, np.asarray(img))


@dataclass(frozen=True)
class TrainResult:
    """What a training run ended with."""

    steps: int
    """Optimisation steps done in total (across resumes)."""
    latent_start_step: int | None
    """Step at which the latent phase began (None: never)."""
    seconds: float
    """Training wall time [s] across resumes."""
    val: dict
    """Metrics of the last validation (see `evaluate`)."""
    model_path: Path
    """The final checkpoint (model.safetensors)."""


LOG_HEADER = ["step", "phase", "loss", "image_mse", "state_mse", "kl", "grad_norm", "seconds"]


def train_forward_model(model_cfg: ForwardModelConfig, train_cfg: TrainConfig, source: BatchSource,
                        out_dir: str | os.PathLike, *, seed: int = 0, minutes: float | None = None,
                        device: str = "cpu", resume: bool = True, progress: bool = True,
                        provenance: dict | None = None, stop_after: int | None = None,
                        init: str | os.PathLike | None = None) -> TrainResult:
    """Train one forward model into `out_dir` (module docstring); resumes from out_dir's last checkpoint.

    stop_after: end this invocation after that many steps, as a kill would but at a checkpoint (the run
    resumes from there); it is not part of the run's settings.  init: a forward-model checkpoint of the
    same architecture to start from (its weights, a fresh optimiser, step 0: a new leg that continues a
    finished run with a new budget); its path and weights' hash are part of the run's settings.
    Returns what the run ended with.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train_dict = train_cfg.to_dict()
    if train_dict["vehicle_weight"] == 1.0:  # the default, as runs from before the field recorded it
        del train_dict["vehicle_weight"]
    run_info = {"model": model_cfg.to_dict(), "train": train_dict, "seed": seed, "minutes": minutes,
                "data": source.description}
    start = None
    if init is not None:
        init_path = checkpoints.paths(init)[0]
        start = load_forward_model(init_path, device=device)
        if start.config.to_dict() != model_cfg.to_dict():
            raise checkpoints.CheckpointError(
                f"{checkpoints.paths(init)[1]}: --init holds another architecture than this run's "
                f"({start.config.variant}, {start.config.to_dict()} vs {model_cfg.to_dict()})")
        run_info["init"] = {"path": str(Path(init_path).resolve()),
                            "weights_sha256": checkpoints.read_meta(init_path)["weights_sha256"]}
    state_path = out / "train_state"
    torch.manual_seed(step_seed(seed, -1))
    model = ForwardModel(model_cfg, source.normaliser).to(device)
    if start is not None:
        model.load_state_dict(start.state_dict())  # the weights and the normaliser it was trained with
    opt = torch.optim.Adam(model.parameters(), lr=train_cfg.lr)
    step, latent_start, elapsed, last_val = 0, None, 0.0, None
    if resume and checkpoints.paths(state_path)[1].exists():
        tensors, meta = checkpoints.load(state_path, kind=STATE_KIND)
        if meta["config"] != json.loads(json.dumps(run_info)):
            raise checkpoints.CheckpointError(
                f"{checkpoints.paths(state_path)[1]}: {out} holds a run with other settings (model, "
                f"schedule, seed, budget or data); use another --out")
        loaded = load_forward_model(out / "last", device=device)
        model.load_state_dict(loaded.state_dict())
        restore_optimizer(opt, {k.removeprefix("opt."): v.to(device) for k, v in tensors.items()},
                          meta["param_groups"])
        step, latent_start, elapsed = meta["step"], meta["latent_start_step"], meta["seconds"]
        last_val = meta.get("val")
        prepare_logs(out, step)
    else:
        prepare_logs(out, None)
    budget = None if minutes is None else minutes * 60.0
    switch_time = None if budget is None else budget * (1.0 - train_cfg.minutes_latent_fraction)
    total = train_cfg.total_steps
    priors = model_cfg.uses_priors
    val_batch = source.val_batch(train_cfg.val_samples, model_cfg.n_cond, train_cfg.val_pred, priors)
    val_header = None

    def validate_and_save(final: bool) -> dict:
        nonlocal val_header
        metrics = evaluate(model, val_batch)
        per = metrics["vehicle_mse"]
        if val_header is None:
            val_header = ["step", "phase", "image_mse", "vehicle_mse", "copy_last_vehicle_mse",
                          "position_error_m"] + [f"vehicle_mse_t{t + 1}" for t in range(len(per))]
            if priors:  # the constant-velocity baseline of the same batch
                val_header += ["prior_vehicle_mse"]
        row = [step, "latent" if latent_start is not None else "deterministic",
               f"{metrics['image_mse_mean']:.6g}", f"{metrics['vehicle_mse_mean']:.6g}",
               f"{metrics['copy_last_vehicle_mse_mean']:.6g}",
               f"{metrics.get('position_error_m_mean', float('nan')):.6g}"] + [f"{v:.6g}" for v in per]
        if priors:
            row.append(f"{metrics['prior_vehicle_mse_mean']:.6g}")
        csv_append(out / "val.csv", val_header, row)
        info = {**(provenance or {}), "run": run_info, "steps": step, "latent_start_step": latent_start,
                "training_seconds": round(elapsed, 1), "device": str(device), "val": metrics}
        save_forward_model(out / "last", model, provenance=info)
        opt_t, groups = optimizer_tensors(opt)
        checkpoints.save(state_path, {f"opt.{k}": v for k, v in opt_t.items()}, kind=STATE_KIND,
                         config=run_info, extra={"step": step, "latent_start_step": latent_start,
                                                 "seconds": elapsed, "param_groups": groups, "val": metrics})
        _write_strip(out / "strip.png", model, val_batch)
        if final:
            save_forward_model(out / "model", model, provenance=info)
        return metrics

    bar = tqdm(total=total, initial=step, disable=not progress, mininterval=5.0, desc=model_cfg.variant)
    model.train()
    batches = source.train_batches(step, train_cfg.batch_size, model_cfg.n_cond, train_cfg.n_pred, priors)
    first_step, reason = step, None
    while step < total:
        reason = stop_reason(step, first_step, stop_after, elapsed, budget)
        if reason is not None:
            break
        if latent_start is None and (step >= train_cfg.deterministic_steps
                                     or (switch_time is not None and elapsed >= switch_time)):
            latent_start = step
        t0 = time.perf_counter()
        s = step_seed(seed, step)
        torch.manual_seed(s)  # dropout
        gen = torch.Generator(device=device).manual_seed(s)  # latent noise
        batch = next(batches).to(device)
        parts = losses(model, batch, latent_start is not None, train_cfg.beta, gen, train_cfg.vehicle_weight)
        opt.zero_grad(set_to_none=True)
        loss = parts["loss"]
        if not torch.isfinite(loss):
            # The reference skips NaN losses; count them in the log instead of stepping.
            grad_norm = float("nan")
        else:
            loss.backward()
            grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip))
            opt.step()
        elapsed += time.perf_counter() - t0
        val = {k: float(v.detach()) for k, v in parts.items()}
        csv_append(out / "log.csv", LOG_HEADER,
                    [step, "latent" if latent_start is not None else "deterministic", f"{val['loss']:.6g}",
                     f"{val['image']:.6g}", f"{val.get('state', math.nan):.6g}",
                     f"{val.get('kl', math.nan):.6g}", f"{grad_norm:.4g}", f"{elapsed:.2f}"])
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{val['loss']:.4g}", phase="z" if latent_start is not None else "det")
        if step % train_cfg.val_every == 0 and step < total:
            t1 = time.perf_counter()
            last_val = validate_and_save(final=False)
            elapsed += time.perf_counter() - t1
    bar.close()
    last_val = end_run(batches, out, reason, validate_and_save,
                       {"steps": step, "latent_start_step": latent_start,
                        "training_seconds": round(elapsed, 1)})
    final = "last" if reason == "paused" else "model"
    return TrainResult(step, latent_start, elapsed, last_val, checkpoints.paths(out / final)[0])
