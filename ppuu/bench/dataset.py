"""Benchmark of the learning-data loader (ppuu.dataset): samples per second of `EpisodeDataset.batch`
and `constant_velocity` on a dataset directory (`bench_loader`)."""

from __future__ import annotations

from pathlib import Path

import torch

from ppuu.dataset import EpisodeDataset


def bench_loader(root: str | Path, batch_sizes: tuple[int, ...] = (16, 64), n_cond: int = 20,
                 n_pred: int = 20, batches: int = 10, seed: int = 0) -> dict:
    """Loader throughput [samples/s] on the calling thread (no prefetch), per batch size and mode:
    stored frames, every frame rendered on the fly, reference-pose targets (stored context + rendered
    targets) and the constant-velocity prediction (rendered targets only).  Set torch's thread count
    before calling (the figures in docs/learning-data.md are for one thread)."""
    import time

    ds = EpisodeDataset(root)
    out: dict = {"root": str(root), "threads": torch.get_num_threads(), "n_cond": n_cond, "n_pred": n_pred,
                 "batches": batches, "frames_stored": ds.frames is not None, "results": {}}
    context = "stored" if ds.frames is not None else "rendered"
    modes = {"rendered": lambda i: ds.batch(i, images="rendered"),
             "reference_targets": lambda i: ds.batch(i, target_frames="reference", images=context),
             "constant_velocity": lambda i: ds.constant_velocity(i)}
    if ds.frames is not None:
        modes = {"stored": lambda i: ds.batch(i), **modes}
    for bsz in batch_sizes:
        for k, (name, fn) in enumerate(modes.items()):
            # Fresh samples per measurement: stored frames read from the disk, not from the page cache
            # that an earlier measurement filled.
            g = torch.Generator().manual_seed(seed + 1000 * k + bsz)
            fn(ds.sample_index("train", bsz, g, n_cond, n_pred))  # warm-up (maps, caches)
            t0 = time.perf_counter()
            for _ in range(batches):
                fn(ds.sample_index("train", bsz, g, n_cond, n_pred))
            dt = time.perf_counter() - t0
            out["results"][f"{name}_b{bsz}"] = {"samples_per_s": round(bsz * batches / dt, 1),
                                                "ms_per_batch": round(1e3 * dt / batches, 1)}
    return out
