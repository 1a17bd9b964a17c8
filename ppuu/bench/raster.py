"""Benchmark of the rasteriser (ppuu.raster): a dense highway jam (`jam_scene`, also used by the tests)
and the wall time of full uint8 observations in it (`bench_rasteriser`).

Speed (`bench_rasteriser`, one thread, a 6-lane jam with ~38 vehicles near each ego, full uint8
observations including neighbour selection): about 6 ms per batch of 150 (~24,000 rasters/s) and
0.6-0.8 ms for a single raster through `render` (per-op overhead), 0.2 ms through `render_single`
(0.15 ms on the I-80 map with NGSIM traffic), on the 2-core development machine.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ppuu.raster import Rasteriser, select_neighbours
from ppuu.static_map import LaneMarking, StaticMap


def jam_scene(
    lanes: int = 6,
    spacing: float = 8.0,
    x_range: tuple[float, float] = (0.0, 480.0),
    lane_width: float = 3.7,
    seed: int = 0,
) -> tuple[StaticMap, torch.Tensor]:
    """A dense jam on a straight highway, for benchmarks and tests.

    Lanes k = 0..lanes-1 span y in [-(k+1) w, -k w] (y = 0 the left edge, DESIGN.md §4), solid edges,
    dashed lines between lanes; one vehicle every `spacing` m in each lane (random sub-metre jitter,
    small heading noise, one in ten a 12 m truck).  -> (static map, vehicles (V, 6) as BOX_FIELDS).
    """
    gen = torch.Generator().manual_seed(seed)
    x0, x1 = x_range
    road_y = -lanes * lane_width
    markings = [LaneMarking(np.array([[x0 - 200, 0.0], [x1 + 200, 0.0]]), "solid")]
    for k in range(1, lanes):
        y = -k * lane_width
        markings.append(LaneMarking(np.array([[x0 - 200, y], [x1 + 200, y]]), "dashed"))
    markings.append(LaneMarking(np.array([[x0 - 200, road_y], [x1 + 200, road_y]]), "solid"))
    road = np.array([[x0 - 200, road_y], [x1 + 200, road_y], [x1 + 200, 0.0], [x0 - 200, 0.0]])
    static = StaticMap.build(markings, [road], (x0 - 60, x1 + 60, road_y - 20, 20))
    per_lane = int((x1 - x0) // spacing)
    xs = x0 + spacing * torch.arange(per_lane, dtype=torch.float32)
    rows = []
    for k in range(lanes):
        x = xs + torch.rand(per_lane, generator=gen) - 0.5
        y = -(k + 0.5) * lane_width + 0.4 * (torch.rand(per_lane, generator=gen) - 0.5)
        angle = 0.04 * (torch.rand(per_lane, generator=gen) - 0.5)
        truck = torch.rand(per_lane, generator=gen) < 0.1
        length = torch.where(truck, torch.tensor(12.0), 4.0 + torch.rand(per_lane, generator=gen))
        width = torch.where(truck, torch.tensor(2.5), 1.7 + 0.3 * torch.rand(per_lane, generator=gen))
        rows.append(torch.stack([x, y, angle.cos(), angle.sin(), length, width], dim=1))
    return static, torch.cat(rows)


def bench_rasteriser(batch: int = 150, repeats: int = 20, threads: int = 1, seed: int = 0) -> dict:
    """Time `Rasteriser.render` (uint8, full pipeline incl. neighbour selection) in a dense jam.

    `jam_scene()`: 6 lanes, a vehicle every 8 m; egos are vehicles of the jam, each excluding itself.
    -> {"rasters_per_s", "ms_per_batch", "ms_per_batch_best", "ms_single", "ms_single_best",
    "ms_single_fast", "ms_single_fast_best", "batch", "mean_neighbours", "threads"}: median (and
    best) wall times over `repeats` batches of `batch` egos, and over single-ego renders with
    `render` (n = 1) and with `render_single` (NumPy), both cycling through different egos, so that
    no cached footprint is reused, and both given the world's full vehicle list.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        static, vehicles = jam_scene(seed=seed)
        raster = Rasteriser(static)
        gen = torch.Generator().manual_seed(seed + 1)
        # Egos drawn from the vehicles away from the ends of the jam.
        inner = torch.nonzero((vehicles[:, 0] > 60) & (vehicles[:, 0] < 420)).flatten()
        pick = inner[torch.randperm(len(inner), generator=gen)[:batch]]
        if len(pick) < batch:
            pick = pick.repeat(batch // len(pick) + 1)[:batch]
        ego = vehicles[pick]
        ego_idx, _ = select_neighbours(ego[:, 0:2], ego[:, 2:4], vehicles, pick)

        def timed(fn, reps):
            fn(0)
            fn(1)
            times = []
            for r in range(reps):
                t0 = time.perf_counter()
                fn(r)
                times.append(time.perf_counter() - t0)
            return float(np.median(times)), float(np.min(times))

        def one(r):
            k = r % batch
            e = ego[k : k + 1]
            raster.render(e[:, 0:2], e[:, 2:4], e[:, 4], e[:, 5], vehicles, pick[k : k + 1])

        ego_np, vehicles_np, pick_np = ego.numpy(), vehicles.numpy(), pick.numpy()

        def one_fast(r):
            k = r % batch
            e = ego_np[k]
            raster.render_single(e[0:2], e[2:4], float(e[4]), float(e[5]), vehicles_np, int(pick_np[k]))

        args = (ego[:, 0:2], ego[:, 2:4], ego[:, 4], ego[:, 5], vehicles, pick)
        t_batch, best_batch = timed(lambda r: raster.render(*args), repeats)
        t_single, best_single = timed(one, max(repeats * 10, 50))
        t_fast, best_fast = timed(one_fast, max(repeats * 10, 50))
        return {
            "rasters_per_s": batch / t_batch,
            "ms_per_batch": 1e3 * t_batch,
            "ms_per_batch_best": 1e3 * best_batch,
            "ms_single": 1e3 * t_single,
            "ms_single_best": 1e3 * best_single,
            "ms_single_fast": 1e3 * t_fast,
            "ms_single_fast_best": 1e3 * best_fast,
            "batch": batch,
            "mean_neighbours": len(ego_idx) / batch,
            "threads": threads,
        }
    finally:
        torch.set_num_threads(previous)
