"""Timing of the policy controllers (ppuu.control.policy): one controller step on consecutive synthetic
windows (`bench_policy`, the paper's Table 2 policy rows) and where one batched forward pass spends its time,
part by part (`profile_policy`, `scripts/bench.py --suite agents`).  Timings only; nothing here is on a
controller's path.
"""

from __future__ import annotations

import os

import torch
from torch import nn

from ppuu import checkpoints
from ppuu.control.policy import PolicyController, observations_from_batch
from ppuu.models.policy import PolicyNet


def bench_policy(checkpoint: str | os.PathLike, batch: int = 1, steps: int = 20, threads: int = 1,
                 method: str | None = None) -> dict:
    """Wall time of one controller step of a policy for `batch` agents on consecutive synthetic windows
    (the timing does not depend on the pixel values).  `threads` intra-op threads (restored after).
    -> {"batch", "threads", "steps", "ms_per_step" (median, warm feature cache), "ms_min",
    "ms_first" (the first call: every window encoded in full), "preset_parameters"}."""
    import statistics
    import time

    from ppuu.train.synthetic import synthetic_batch

    meta = checkpoints.read_meta(checkpoint)
    ctl = PolicyController(method or meta.get("provenance", {}).get("method", "cfm-km-pl"), checkpoint)
    data = synthetic_batch(batch, 20, steps, torch.Generator().manual_seed(0))
    obs = observations_from_batch(data, steps + 1)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        times = []
        for o in obs:
            t0 = time.perf_counter()
            ctl.act(o)
            times.append((time.perf_counter() - t0) * 1e3)
    finally:
        torch.set_num_threads(old)
    return {"batch": batch, "threads": threads, "steps": steps, "ms_per_step": statistics.median(times[1:]),
            "ms_min": min(times[1:]), "ms_first": times[0],
            "preset_parameters": ctl.policy.parameter_counts()["total"]}


def profile_policy(policy: PolicyNet, batch: int = 150, threads: int = 1, repeats: int = 3,
                   autocast_bf16: bool = False, channels_last: bool = False, seed: int = 0) -> dict:
    """Where one batched forward pass of a policy spends its time: median wall time [ms] of each part
    on `batch` synthetic windows (uint8 rasters, the co-simulation's), `threads` intra-op threads
    (restored after), and the multiply-accumulates of each part (`PolicyNet.macs_per_sample`).

    Parts: 'to_float' (uint8 -> float32 / 255 of what the encoder reads: every window's n_cond frames
    for a stacked policy, the newest frame for a per-frame one with a warm cache), each encoder
    convolution with its activation ('encoder.net.0', ...; per-frame: 'frame_encoder.net.0', ... on one
    frame per agent, and 'mixer'), 'state_encoder', 'proj', 'fc' (the heads), 'clamp'.
    `autocast_bf16`: the same under CPU bf16 autocast (numerics change); `channels_last`: a stacked
    policy's input and convolutions in channels-last memory (`PolicyController.channels_last`; the
    policy's weights are converted in place).  -> {"batch", "threads",
    "ms": {part: ms}, "ms_total", "macs_per_vehicle": {...}, "gflop_per_s" (achieved, whole pass)}."""
    import contextlib
    import statistics
    import time

    c = policy.config
    g = torch.Generator().manual_seed(seed)
    frames = 1 if policy.per_frame else c.n_cond
    u8 = (torch.rand(batch, frames, c.channels, 117, 24, generator=g) < 0.15).to(torch.uint8) * 255
    states = torch.randn(batch, c.n_cond, c.state_dim, generator=g)
    if channels_last and policy.per_frame:
        raise ValueError("profile_policy: channels_last is for stacked policies")
    if channels_last:
        policy.to(memory_format=torch.channels_last)
    enc = policy.frame_encoder.net if policy.per_frame else policy.encoder.net
    prefix = "frame_encoder.net" if policy.per_frame else "encoder.net"
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if autocast_bf16 else contextlib.nullcontext
    passes: list[dict[str, float]] = []
    flat = u8.flatten(0, 1) if policy.per_frame else u8.flatten(1, 2)  # what the first convolution reads
    if channels_last:
        buf = torch.empty(batch, 117, 24, flat.shape[1]).permute(0, 3, 1, 2)  # NCHW view of NHWC memory
    else:
        buf = torch.empty(flat.shape)

    def timed(name, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        passes[-1][name] = passes[-1].get(name, 0.0) + (time.perf_counter() - t0) * 1e3
        return out

    try:
        with torch.inference_mode(), ctx():
            for _ in range(repeats + 1):  # the first pass creates the kernels' primitives: not timed
                passes.append({})
                # Into a reused buffer, as PolicyController converts.
                h = timed("to_float", lambda: buf.copy_(flat).div_(255.0))
                name = None
                for i, m in enumerate(enc):
                    if isinstance(m, nn.Conv2d):
                        name = f"{prefix}.{i}"
                    h = timed(name, m, h)
                if policy.per_frame:  # the cached n_cond - 1 frames' features join the new one
                    h = h.view(batch, -1, *h.shape[1:]).expand(batch, c.n_cond, *h.shape[1:])
                    h = timed("mixer", policy.mixer, h.flatten(1, 2))
                zs = (states - policy.state_mean) / policy.state_std
                s = timed("state_encoder", policy.state_encoder, zs.flatten(1))
                p = timed("proj", policy.proj, h.flatten(1) + s)
                a = timed("fc", policy.fc, p)
                timed("clamp", policy.clamp_and_denormalise, a.float())
    finally:
        torch.set_num_threads(old)
    ms = {k: statistics.median(p[k] for p in passes[1:]) for k in passes[0]}
    macs = policy.macs_per_sample(new_frames_only=policy.per_frame)
    total = sum(ms.values())
    return {"batch": batch, "threads": threads, "autocast_bf16": autocast_bf16,
            "channels_last": channels_last, "ms": ms, "ms_total": total,
            "macs_per_vehicle": macs, "gflop_per_s": 2 * macs["total"] * batch / (total * 1e-3) / 1e9}
