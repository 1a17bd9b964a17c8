"""Prediction quality of forward models against non-learned predictions, and shipped-checkpoint checks.

`quality_table` measures, on a fixed sample of the val split, the image error of the vehicle channel per
horizon step of each model's deterministic unroll (z = 0) against the truth, beside three non-learned
predictions rendered by the dataset with the same rasteriser: copy-last-frame, constant velocity (every
other vehicle keeps its speed and heading from the last context frame) and the truth itself (zero).
CFM and CFM-KM are scored on frames centred on the logged ego poses ("actual"), conditioned on the
logged actions; DFM-KM on frames centred on the zero-action reference trajectory ("reference"), which is
what it predicts; each baseline is given for both.

`write_fixed_batch` / `read_fixed_batch` / `fixed_batch_metrics`: a small fixed val batch stored as
uint8 + float32 arrays in a compressed .npz (no pickles), on which a shipped checkpoint's recorded
metric can be reproduced without the dataset.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ppuu.batch import Batch
from ppuu.models import ForwardModel
from ppuu.raster_spec import CH_VEHICLES
from ppuu.train.forward import _conditions, evaluate, target_frames_for


def _per_step(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Summed over samples: vehicle-channel MSE and all-channel MSE per step, (T,) float64 each."""
    err = (pred - target) ** 2
    return err[:, :, CH_VEHICLES].mean((2, 3)).sum(0).double(), err.mean((2, 3, 4)).sum(0).double()


@torch.no_grad()
def quality_table(dataset_root: str | os.PathLike, models: dict[str, ForwardModel], samples: int = 256,
                  seed: int = 1, horizon: int = 30, chunk: int = 16) -> dict:
    """-> {"actual"|"reference": {"vehicle_mse": {name: [T floats]}, "image_mse": {...}}, settings}.

    Names: 'copy-last-frame', 'constant-velocity', 'truth' and the keys of `models`.
    """
    from ppuu.dataset import open_dataset
    from ppuu.dataset_store import SampleIndex

    ds = open_dataset(dataset_root)
    index = ds.fixed_index("val", samples, seed, 20, horizon)
    modes = sorted({target_frames_for(m.config.variant) for m in models.values()} | {"actual", "reference"})
    out: dict = {"samples": samples, "seed": seed, "horizon": horizon, "split": "val",
                 "dataset": str(Path(dataset_root).resolve())}
    for mode in modes:
        names = ["truth", "copy-last-frame", "constant-velocity"] + [
            k for k, m in models.items() if target_frames_for(m.config.variant) == mode]
        veh = {k: torch.zeros(horizon, dtype=torch.float64) for k in names}
        img = {k: torch.zeros(horizon, dtype=torch.float64) for k in names}
        for i in range(0, samples, chunk):
            sl = slice(i, i + chunk)
            sub = SampleIndex(index.episodes[sl], index.starts[sl], index.n_cond, index.n_pred)
            batch = ds.batch(sub, target_frames=mode)
            tgt = batch.target_images
            cv = ds.constant_velocity(sub, target_frames=mode)
            preds = {"truth": tgt, "copy-last-frame": batch.context_images[:, -1:].expand_as(tgt),
                     "constant-velocity": cv}
            batch = replace(batch, prior_images=cv)  # what a model with prior 'constant-velocity' corrects
            for k in names[3:]:
                m = models[k].eval()
                r = m.unroll(batch.context_images, batch.context_states, **_conditions(m, batch, horizon))
                preds[k] = r.images
            for k in names:
                v, a = _per_step(preds[k], tgt)
                veh[k] += v
                img[k] += a
        out[mode] = {"vehicle_mse": {k: (v / samples).tolist() for k, v in veh.items()},
                     "image_mse": {k: (v / samples).tolist() for k, v in img.items()}}
    return out


FIXED_BATCH_FIELDS = ("context_images", "context_states", "actions", "target_images_actual",
                      "target_images_reference", "target_states", "car_sizes")


def write_fixed_batch(dataset_root: str | os.PathLike, path: str | os.PathLike, samples: int = 8,
                      seed: int = 7, horizon: int = 30) -> Path:
    """A fixed val batch (both target modes) as a compressed .npz: images uint8, the rest float32."""
    from ppuu.dataset import open_dataset

    ds = open_dataset(dataset_root)
    index = ds.fixed_index("val", samples, seed, 20, horizon)
    actual = ds.batch(index, target_frames="actual")
    reference = ds.batch(index, target_frames="reference")

    def u8(x: torch.Tensor) -> np.ndarray:
        return (x * 255.0 + 0.5).clamp(0, 255).to(torch.uint8).numpy()

    arrays = {
        "context_images": u8(actual.context_images),
        "context_states": actual.context_states.numpy(),
        "actions": actual.actions.numpy(),
        "target_images_actual": u8(actual.target_images),
        "target_images_reference": u8(reference.target_images),
        "target_states": actual.target_states.numpy(),
        "car_sizes": actual.car_sizes.numpy(),
        "episodes": index.episodes,
        "starts": index.starts,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def priors_path(path: str | os.PathLike) -> Path:
    """Where the constant-velocity frames of a fixed-batch .npz are kept: BATCH-priors.npz beside it
    (a file of its own, so that the batch file and the metrics recorded against its hash stay as they
    were)."""
    path = Path(path)
    return path.with_name(path.stem + "-priors.npz")


def write_fixed_priors(dataset_root: str | os.PathLike, path: str | os.PathLike) -> Path:
    """The constant-velocity prediction (`EpisodeDataset.constant_velocity`, both target modes, uint8) of
    the samples of the fixed-batch .npz `path`, written to `priors_path(path)`: what a forward model with
    prior 'constant-velocity' corrects."""
    from ppuu.dataset import open_dataset
    from ppuu.dataset_store import SampleIndex

    ds = open_dataset(dataset_root)
    with np.load(path, allow_pickle=False) as z:
        episodes, starts, T = z["episodes"], z["starts"], z["actions"].shape[1]
    index = SampleIndex(episodes, starts, 20, T)
    arrays = {f"prior_images_{mode}": (ds.constant_velocity(index, mode) * 255.0 + 0.5).clamp(0, 255)
              .to(torch.uint8).numpy() for mode in ("actual", "reference")}
    out = priors_path(path)
    np.savez_compressed(out, **arrays)
    return out


def read_fixed_batch(path: str | os.PathLike, target_frames: str) -> Batch:
    """The Batch of a fixed-batch .npz with the targets of `target_frames` ('actual' or 'reference');
    with its constant-velocity frames (`prior_images`) where `priors_path(path)` exists."""
    if target_frames not in ("actual", "reference"):
        raise ValueError(f"target_frames: 'actual' or 'reference', got {target_frames!r}")
    with np.load(path, allow_pickle=False) as z:
        a = {k: torch.from_numpy(z[k].copy()) for k in FIXED_BATCH_FIELDS}
    img = lambda t: t.to(torch.float32) / 255.0  # noqa: E731
    priors = None
    if priors_path(path).is_file():
        with np.load(priors_path(path), allow_pickle=False) as z:
            priors = img(torch.from_numpy(z[f"prior_images_{target_frames}"].copy()))
    b, T = a["actions"].shape[:2]
    return Batch(context_images=img(a["context_images"]), context_states=a["context_states"],
                 actions=a["actions"], target_images=img(a[f"target_images_{target_frames}"]),
                 target_states=a["target_states"], ego_images=torch.zeros(b, 1, 117, 24),
                 car_sizes=a["car_sizes"], target_costs=torch.zeros(b, T, 3), prior_images=priors)


def fixed_batch_metrics(model: ForwardModel, path: str | os.PathLike) -> dict:
    """`evaluate` (z = 0, eval mode) of `model` on a fixed-batch .npz, with the variant's target frames."""
    return evaluate(model, read_fixed_batch(path, target_frames_for(model.config.variant)))
