"""Benchmark of the DFM-KM MPC optimiser (ppuu.mpc): a synthetic I-80-like scene with its frames
(`_bench_scene`, also used by the tests) and the time of one planning step in it (`bench_mpc`)."""

from __future__ import annotations

import statistics
import time

import torch

from ppuu import kinematics
from ppuu.mpc import DfmKmMpc, DfmKmMpcConfig
from ppuu.raster_spec import CH_LANES, CH_OFFROAD, CH_VEHICLES


def _bench_scene(batch: int, horizon: int = 30, seed: int = 0, dtype=torch.float32, first_lane: int = 2):
    """A synthetic I-80-like scene: 6 lanes of 3.7 m, off-road on both sides, traffic at constant
    velocity, rendered around each ego's constant-velocity reference with anti-aliased edges.
    Returns (ego_states (B,5), ref_states (B,T,5), frames (B,T,3,117,24), lengths, widths)."""
    from ppuu.raster_spec import DEFAULT_SPEC as spec

    gen = torch.Generator().manual_seed(seed)
    lanes, lw, dt = 6, 3.7, kinematics.DT
    b = torch.arange(batch)
    lane = (b + first_lane) % lanes
    v = 8.0 + (b * 7 % 20).to(dtype)
    ego = torch.stack(
        [torch.full((batch,), 100.0), -(lane.to(dtype) + 0.5) * lw, torch.ones(batch), torch.zeros(batch), v],
        dim=1,
    ).to(dtype)
    lengths = torch.full((batch,), 4.6, dtype=dtype)
    widths = torch.full((batch,), 1.9, dtype=dtype)
    ref = kinematics.rollout(ego, torch.zeros(batch, horizon, 2, dtype=dtype))
    # Other cars: per ego, 3 per lane within +-40 m, constant speed.
    n = lanes * 3
    car_lane = torch.arange(n) % lanes
    car_x = 100.0 + (torch.rand(batch, n, generator=gen) * 80 - 40)
    car_y = -(car_lane.to(dtype) + 0.5) * lw + torch.randn(batch, n, generator=gen) * 0.3
    car_v = v[:, None] + torch.randn(batch, n, generator=gen) * 2.0
    t = (torch.arange(horizon) + 1).to(dtype) * dt
    fwd, left = spec.pixel_offsets(dtype=dtype)
    centre = ref[..., :2] + lengths[:, None, None] / 2 * ref[..., 2:4]  # (B, T, 2)
    wx = centre[..., 0, None, None] + fwd[:, None]  # (B, T, rows, 1): heading is +x
    wy = centre[..., 1, None, None] + left[None, :]  # (B, T, 1, cols)
    px = spec.pixel

    def cover(d, half):  # anti-aliased coverage of |d| <= half
        return ((half - d.abs()) / px + 0.5).clamp(0.0, 1.0)

    frames = torch.zeros(batch, horizon, 3, spec.rows, spec.cols, dtype=dtype)
    for k in range(lanes + 1):
        frames[:, :, CH_LANES] = torch.maximum(
            frames[:, :, CH_LANES], (1 - (wy + k * lw).abs() / px).clamp_min(0.0).expand_as(frames[:, :, 0])
        )
    off = cover(wy + lanes * lw / 2, lanes * lw / 2)
    frames[:, :, CH_OFFROAD] = (1 - off).expand_as(frames[:, :, 0])
    cx = car_x[:, None, :] + car_v[:, None, :] * t[None, :, None]  # (B, T, n)
    for c in range(n):
        box = cover(wx - cx[:, :, c, None, None], 2.3) * cover(wy - car_y[:, None, c, None, None], 0.95)
        frames[:, :, CH_VEHICLES] = torch.maximum(frames[:, :, CH_VEHICLES], box)
    return ego, ref, frames, lengths, widths


def bench_mpc(batch: int = 1, repeats: int = 10, threads: int = 1, backend: str = "sparse") -> dict:
    """Time of one DFM-KM planning step (the whole `plan` call, frames given) for `batch` egos.

    Uses the synthetic scene of `_bench_scene` (egos cycling through the lanes from the third:
    batch 1 is a middle lane) and `threads` intra-op threads (restored after).  Returns
    {"batch", "backend", "threads", "repeats", "ms_per_step" (median wall time), "ms_min",
    "cpu_ms_per_step" (median CPU time of this thread: robust to other processes on the machine),
    "ms_per_ego" (median wall / batch), "pixels_per_frame" (non-zero entries per frame)}.
    """
    ego, ref, frames, lengths, widths = _bench_scene(batch)
    mpc = DfmKmMpc(DfmKmMpcConfig(backend=backend))
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        mpc.plan(ego, ref, frames, lengths, widths)  # warm-up (allocates the workspace)
        wall, cpu = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            mpc.plan(ego, ref, frames, lengths, widths)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    finally:
        torch.set_num_threads(old)
    img = frames[:, :, :3]
    occupied = ((img[:, :, CH_LANES] > 0) | (img[:, :, CH_OFFROAD] > 0)).sum()
    occupied = occupied + (img[:, :, CH_VEHICLES] > 0).sum()
    med = statistics.median(wall) * 1e3
    return {
        "batch": batch,
        "backend": backend,
        "threads": threads,
        "repeats": repeats,
        "ms_per_step": med,
        "ms_min": min(wall) * 1e3,
        "cpu_ms_per_step": statistics.median(cpu) * 1e3,
        "ms_per_ego": med / batch,
        "pixels_per_frame": float(occupied) / (batch * frames.shape[1]),
    }
