"""The ego-centred rasteriser: a static world-frame road map plus oriented vehicle boxes in, rasters out.

Pure torch (no SUMO), batched over any number of egos at once, so that the co-simulation, the dataset
and the planners' environment predictors (which render predicted futures, n = egos x T) share one
renderer.  Outputs carry no gradient (rendering runs under `torch.no_grad`).  The road map itself
(`StaticMap`, `LaneMarking`, `MapConfig`) is built by ppuu.static_map and re-exported here.

Geometry (ppuu/raster_spec.py, DESIGN.md §4).  The world frame has x along the road, y to the left.
An ego is given by its geometric centre c (x, y) [m] and unit heading u (u_x, u_y); its left normal is
n = (-u_y, u_x).  Pixel (i, j) of its raster has its centre at the world point

    c + f_i u + l_j n,    f_i = (ROWS/2 - i - 0.5) p,    l_j = (COLS/2 - j - 0.5) p,

with p = 0.617 m: row 0 lies ahead, column 0 on the ego's left, row 58 and the boundary between
columns 11 and 12 pass through the centre.  Channels (raster_spec.CH_*): 0 lane markings, 1 other
vehicles, 2 off-road, 3 the ego's own footprint.  Every channel is a pixel's *area coverage*.

Anti-aliasing.  A pixel's value is the fraction of its area the feature covers (a box filter of width
p), so that lines a quarter of a pixel wide stay visible and nothing flickers when the ego moves by a
fraction of a pixel: the summed intensity of a feature is invariant to sub-pixel shifts.

* Static channels (`render_static`): the pre-filtered map of ppuu.static_map, which holds at every
  point the coverage of a p x p pixel centred there, sampled bilinearly at the pixel centres
  (`grid_sample`, `align_corners=False`, border padding).
* Vehicles (`render_vehicles`): oriented rectangles with a separable box-filter coverage in the
  vehicle's own frame (dx along its heading, dy across, in metres; phi its angle to the ego):

      cov = ramp(L/2 - |dx|) * ramp(W/2 - |dy|),   ramp(e) = clamp(e / r + 1/2, 0, min(size / r, 1)),
      r = p (1 + (sqrt(2) - 1) sin^2(2 phi)),

  phi being the box's angle to the ego.  With r = p this is the exact coverage of a box aligned with
  the ego; a pixel projected onto the axes of a box at 45 degrees is sqrt(2) p wide, and without the
  wider ramp there the summed coverage would be up to 3.5% off the box's area (aliasing of the ramp's
  kinks).  With it, the sum is within 1% of the area at any angle and sub-pixel offset for
  vehicle-sized boxes (tested).  Each vehicle is evaluated only over a window of pixels around it
  (rows x columns of the largest window in its size group: cars, or long vehicles), with no Python
  loop over vehicles, and scatter-added into the raster; overlapping vehicles combine by
  clamp(sum, 1), which is exact for vehicles that touch without overlapping.  Vehicles that cannot
  touch an ego's raster are culled before that (`select_neighbours`, conservative).

Use: `StaticMap.build(markings, drivable, bounds)` once per road, then `Rasteriser(map).render(...)`
for full observations from one world list of vehicles, or the parts (`render_static`,
`render_vehicles`, `render_ego`).  Output: float in [0, 1] or uint8 with u8 = floor(255 v + 0.5)
(round half up).  On CPU all results are deterministic; on CUDA `scatter_add_` uses atomics, so
overlapping vehicles' float sums may differ in the last bit between runs.  `Rasteriser.render_single`
renders one ego's uint8 raster in NumPy (the co-simulation's per-step path): the same formulas with
other float rounding (float64 coordinates), equal to `render` to within one count (on well under 1%
of the pixels, where 255 v + 0.5 lies within rounding of an integer; the ego channel exactly).

Layout: `ppuu.raster.torch_render` the batched torch renderer (`render_static`, `render_vehicles`, the
splat kernels, neighbour selection, `Rasteriser`), `ppuu.raster.single_ego` the NumPy single-ego path
(`_SingleEgo`, behind `Rasteriser.render_single`), `ppuu.raster.common` what both use (`BOX_FIELDS`, the
input checks, the ego footprint, `to_uint8`).  Import from `ppuu.raster`.

Speed: ppuu.bench.raster (`bench_rasteriser`, with the `jam_scene` it renders).
"""

from __future__ import annotations

# `_SingleEgo` and `_splat_boxes` are private, kept at their old address (the one-module ppuu.raster)
# for pickles and callers written against it.
from ppuu.raster.common import BOX_FIELDS, render_ego, to_uint8
from ppuu.raster.single_ego import _SingleEgo as _SingleEgo
from ppuu.raster.torch_render import (
    Rasteriser,
    gather_neighbours,
    render_static,
    render_vehicles,
    select_neighbours,
)
from ppuu.raster.torch_render import _splat_boxes as _splat_boxes
from ppuu.static_map import LaneMarking, MapConfig, StaticMap

__all__ = [
    "BOX_FIELDS",
    "LaneMarking",
    "MapConfig",
    "Rasteriser",
    "StaticMap",
    "gather_neighbours",
    "render_ego",
    "render_static",
    "render_vehicles",
    "select_neighbours",
    "to_uint8",
]
