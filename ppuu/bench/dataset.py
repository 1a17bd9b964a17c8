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


def bench_render_vs_step(root: str | Path, rounds: int = 5, seed: int = 0) -> dict:
    """Whether rendering frames on the fly can keep up with training (issue 19 item 2), per consumer at
    its preset's batch shape: seconds per batch of `EpisodeDataset.batch(images="rendered")` (what a
    boxes-only dataset costs the loader thread) against seconds per optimisation step of that consumer
    on the same batch (forward model: `ppuu.train.forward.losses` of the cpu CFM-KM; behaviour cloning:
    `ppuu.train.mpur.imitation_loss` of the cpu policy at batch 32).  Interleaved, median of `rounds`;
    set the torch thread count before calling.  A ratio render / step below 1 means a prefetching loader
    hides the renders entirely behind the step (it runs on its own thread)."""
    import statistics
    import time
    from types import SimpleNamespace

    from ppuu.models.config import model_config, train_config
    from ppuu.models.forward import ForwardModel
    from ppuu.models.policy import PolicyNet, policy_config
    from ppuu.train.forward import losses
    from ppuu.train.mpur import imitation_loss
    from ppuu.train.policy import policy_normaliser
    from ppuu.train.policy_config import train_config as policy_train_config

    ds = EpisodeDataset(root)
    torch.manual_seed(seed)
    fm_train = train_config("cpu")
    fm = ForwardModel(model_config("cpu", "cfm-km"), ds.normaliser)
    policy = PolicyNet(policy_config("cpu"), policy_normaliser(SimpleNamespace(normaliser=ds.normaliser),
                                                               policy_train_config("cpu")))
    consumers = {
        "forward_model_cpu": (fm, fm_train.batch_size, fm.config.n_cond, fm_train.n_pred,
                              lambda b: losses(fm, b, latent=False, beta=0.0)["loss"]),
        "cloning_cpu_b32": (policy, 32, policy.config.n_cond, 1, lambda b: imitation_loss(policy, b)),
    }
    out: dict = {"root": str(root), "threads": torch.get_num_threads(), "rounds": rounds, "results": {}}
    g = torch.Generator().manual_seed(seed)
    for name, (model, bsz, nc, npred, loss_of) in consumers.items():
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        render_s, step_s = [], []
        for r in range(rounds + 1):  # round 0 warms up
            index = ds.sample_index("train", bsz, g, nc, npred)
            t0 = time.perf_counter()
            batch = ds.batch(index, images="rendered")
            t1 = time.perf_counter()
            loss = loss_of(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            t2 = time.perf_counter()
            if r:
                render_s.append(t1 - t0)
                step_s.append(t2 - t1)
        render, step = statistics.median(render_s), statistics.median(step_s)
        out["results"][name] = {"batch": bsz, "frames_per_batch": bsz * (nc + npred),
                                "render_s": round(render, 4), "step_s": round(step, 4),
                                "render_over_step": round(render / step, 3)}
    return out
