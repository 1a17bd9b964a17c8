"""The ego-centred rasteriser: a static world-frame road map plus oriented vehicle boxes in, rasters out.

Pure torch (no SUMO), batched over any number of egos at once, so that the co-simulation, the dataset
and the planners' environment predictors (which render predicted futures, n = egos x T) share one
renderer.  Outputs carry no gradient (rendering runs under `torch.no_grad`).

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

* Static map (`StaticMap`): lane markings and the drivable area are rasterised once onto a fine world
  grid (cell p/4 = 0.154 m) with exact area coverage per cell (markings: lateral strip overlap times
  the painted fraction along the line; the drivable area: scan-line fill with exact horizontal
  coverage on 4 sub-scan-lines per cell), then filtered with a box of width p in x and y.  The
  filtered map holds at every point the coverage of a p x p pixel centred there (axis-aligned in the
  world, which for highway headings of a few degrees is the ego's pixel), and `render_static` samples
  it bilinearly at the pixel centres (`grid_sample`, `align_corners=False`, fine cell k centred at
  origin + (k + 0.5) cell, so sampling reproduces the cell values at cell centres).
* Lane markings are painted `MapConfig.line_width` = 0.15 m wide; coverage is multiplied by
  `line_gain` = p / line_width (4.11, close to PPUU's x4) and clamped to 1, so the lane channel reads
  "how much of one line crosses this pixel": a line centred on a pixel column reads 1.0, a line on a
  column boundary 0.5 + 0.5, and a line's intensity summed across it is 1 per row at any sub-pixel
  offset.  (A larger gain would make the straddling case brighter, but then the centred case
  saturates and the sum starts to depend on the offset, which is the flicker this design removes.)
  Dashed lines: 3 m painted, 9 m gap (US standard), painted where s mod 12 m < 3 m, s being the arc
  length along the polyline counted from the world x of its first vertex (for lines along +x: where
  x mod 12 < 3).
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

Speed (`bench_rasteriser`, one thread, a 6-lane jam with ~38 vehicles near each ego, full uint8
observations including neighbour selection): about 6 ms per batch of 150 (~24,000 rasters/s) and
0.6-0.8 ms for a single raster through `render` (per-op overhead), 0.2 ms through `render_single`
(0.15 ms on the I-80 map with NGSIM traffic), on the 2-core development machine.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ppuu.raster_spec import CH_EGO, CH_LANES, CH_OFFROAD, CH_VEHICLES, DEFAULT_SPEC, RasterSpec

BOX_FIELDS = ("x", "y", "ux", "uy", "length", "width")
"""Columns of a vehicle box tensor (..., 6): geometric centre x, y [m], unit heading u_x, u_y (world
frame), length and width [m]."""

LINE_KINDS = ("solid", "dashed")

_HEADING_TOL = 1e-3
"""How far |u| may be from 1 before a heading is rejected (float32 round trips stay far below)."""

_RAMP_45 = math.sqrt(2.0)
"""Width [pixels] of the vehicles' anti-aliasing ramp for a box at 45 degrees to the ego."""

_MAX_FINE_CELLS = 64_000_000
"""Refuse fine map grids above this many cells (about 0.5 GB at float32 for two channels)."""


@dataclass(frozen=True)
class LaneMarking:
    """One painted lane marking in the world frame."""

    points: np.ndarray
    """Polyline vertices (N, 2) [m], N >= 2, world frame."""
    kind: str = "solid"
    """"solid" or "dashed" (3 m painted, 9 m gap)."""


@dataclass(frozen=True)
class MapConfig:
    """How a `StaticMap` is rasterised."""

    fine_factor: int = 4
    """Fine world-grid cells per raster pixel edge (cell = pixel / fine_factor; 4 -> 0.154 m)."""
    line_width: float = 0.15
    """Painted width of a lane marking [m]."""
    line_gain: float | None = None
    """Multiplier on the lane markings' area coverage before clamping to 1; None = pixel / line_width,
    so that one line crossing a pixel fully reads 1."""
    dash_length: float = 3.0
    """Painted length of a dash [m]."""
    dash_gap: float = 9.0
    """Gap between dashes [m]."""
    sub_scanlines: int = 4
    """Scan lines per fine cell row for the drivable-area fill (vertical anti-aliasing)."""
    chunk_length: float = 8.0
    """Marking segments are painted in pieces of at most this length [m] (keeps bounding boxes tight)."""


class StaticMap:
    """The road, pre-filtered on a fine world grid: lane markings and off-road.

    `channels` (2, H, W) float32 holds, at fine cell (r, k) centred on the world point
    (x0 + (k + 0.5) cell, y0 + (r + 0.5) cell), (x0, y0) = `origin`: channel 0 the lane-marking
    intensity, channel 1 the off-road coverage of a raster pixel centred there.  The outermost ring of
    cells lies just outside `bounds` and holds "no marking, off-road"; sampling clamps to it
    (`padding_mode="border"`), so everything beyond the bounds reads off-road: the bounds must cover
    all that any ego can see (its position +- 37 m).  Build it with `StaticMap.build`.
    """

    def __init__(
        self,
        channels: torch.Tensor,
        origin: tuple[float, float],
        cell: float,
        spec: RasterSpec = DEFAULT_SPEC,
        config: MapConfig | None = None,
    ):
        if channels.ndim != 3 or channels.shape[0] != 2 or min(channels.shape[1:]) < 3:
            raise ValueError(f"StaticMap channels must be (2, H >= 3, W >= 3), got {channels.shape}")
        self.channels = channels
        self.origin = (float(origin[0]), float(origin[1]))
        self.cell = float(cell)
        self.spec = spec
        self.config = config or MapConfig()
        # The ego-frame pixel grid never changes, only the pose, and the sampling grid is affine in the
        # pixel offsets: grid[e, p, d] = sum_k [f_p, l_p, 1]_k A[e, k, d].  Written as one matrix
        # product (n, 6) @ (6, rows * cols * 2), it comes out in grid_sample's layout directly.
        forward, left = spec.pixel_offsets(dtype=channels.dtype, device=channels.device)
        ones = torch.ones(spec.rows * spec.cols, dtype=channels.dtype, device=channels.device)
        terms = torch.stack(
            [forward.repeat_interleave(spec.cols), left.repeat(spec.rows), ones]
        )  # (3, rows * cols)
        basis = torch.zeros((3, 2, spec.rows * spec.cols, 2), dtype=channels.dtype)
        basis = basis.to(channels.device)
        basis[:, 0, :, 0] = terms
        basis[:, 1, :, 1] = terms
        self._grid_basis = basis.view(6, -1)
        self._byte_ready: torch.Tensor | None = None

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) [m] covered by the fine grid inside its outer ring."""
        h, w = self.channels.shape[1:]
        x0, y0 = self.origin
        c = self.cell
        return (x0 + c, x0 + (w - 1) * c, y0 + c, y0 + (h - 1) * c)

    @property
    def device(self) -> torch.device:
        return self.channels.device

    def to(self, device: torch.device | str) -> StaticMap:
        """A copy of the map on another device."""
        return StaticMap(self.channels.to(device), self.origin, self.cell, self.spec, self.config)

    def byte_ready(self) -> torch.Tensor:
        """255 * channels + 0.5 (cached): bilinear sampling commutes with this affine map, so samples
        of it only need truncating to become the uint8 raster (round half up)."""
        if self._byte_ready is None:
            self._byte_ready = self.channels * 255.0 + 0.5
        return self._byte_ready

    @classmethod
    def build(
        cls,
        markings: Sequence[LaneMarking | tuple[np.ndarray, str]],
        drivable: Sequence[np.ndarray],
        bounds: tuple[float, float, float, float],
        spec: RasterSpec = DEFAULT_SPEC,
        config: MapConfig | None = None,
    ) -> StaticMap:
        """Rasterise and pre-filter world-frame road geometry.

        markings: lane markings, `LaneMarking` or (points (N, 2) [m], kind) pairs.
        drivable: drivable-area polygons, each (N, 2) [m] (either orientation, closed or not); the
            drivable area is their union, off-road is everything else.
        bounds: (x_min, x_max, y_min, y_max) [m] of the world area to cover.
        """
        config = config or MapConfig()
        _check_config(config)
        x_min, x_max, y_min, y_max = _check_bounds(bounds)
        cell = spec.pixel / config.fine_factor
        # One ring cell on each side, outside the bounds.
        w = int(math.ceil((x_max - x_min) / cell - 1e-9)) + 2
        h = int(math.ceil((y_max - y_min) / cell - 1e-9)) + 2
        if w * h > _MAX_FINE_CELLS:
            raise ValueError(
                f"bounds {bounds} need a {h} x {w} fine grid (> {_MAX_FINE_CELLS} cells); "
                "cover a smaller area or lower MapConfig.fine_factor"
            )
        lines = [_check_marking(m, k) for k, m in enumerate(markings)]
        polys = [_check_polygon(p, k) for k, p in enumerate(drivable)]
        x0, y0 = x_min - cell, y_min - cell

        lanes = np.zeros((h, w), dtype=np.float64)
        for points, kind in lines:
            _paint_polyline(lanes, points, kind == "dashed", x0, y0, cell, config)
        np.clip(lanes, 0.0, 1.0, out=lanes)
        road = _fill_polygons(polys, x0, y0, cell, h, w, config.sub_scanlines)

        fine = torch.from_numpy(np.stack([lanes, road]))[None]  # (1, 2, H, W) float64
        taps = torch.from_numpy(_box_taps(config.fine_factor))
        k = taps.numel()
        fine = F.conv2d(fine, taps.view(1, 1, 1, k).expand(2, 1, 1, k), padding=(0, k // 2), groups=2)
        fine = F.conv2d(fine, taps.view(1, 1, k, 1).expand(2, 1, k, 1), padding=(k // 2, 0), groups=2)
        gain = config.line_gain if config.line_gain is not None else spec.pixel / config.line_width
        fine = fine[0]
        fine[0].mul_(gain)
        fine.clamp_(0.0, 1.0)
        fine[1] = 1.0 - fine[1]  # drivable -> off-road
        for ring in (fine[:, 0], fine[:, -1], fine[:, :, 0], fine[:, :, -1]):
            ring[0] = 0.0
            ring[1] = 1.0
        return cls(fine.to(torch.float32).contiguous(), (x0, y0), cell, spec, config)


# ----------------------------------------------------------------------------------------------
# Building the static map (NumPy, float64, once)
# ----------------------------------------------------------------------------------------------


def _check_config(config: MapConfig) -> None:
    if not isinstance(config.fine_factor, int) or config.fine_factor < 1:
        raise ValueError(f"MapConfig.fine_factor must be an integer >= 1, got {config.fine_factor}")
    if not config.line_width > 0:
        raise ValueError(f"MapConfig.line_width must be > 0 m, got {config.line_width}")
    if config.line_gain is not None and not config.line_gain > 0:
        raise ValueError(f"MapConfig.line_gain must be > 0 or None, got {config.line_gain}")
    if not (config.dash_length > 0 and config.dash_gap >= 0):
        raise ValueError(
            f"MapConfig.dash_length must be > 0 and dash_gap >= 0 m, got "
            f"{config.dash_length}, {config.dash_gap}"
        )
    if config.sub_scanlines < 1:
        raise ValueError(f"MapConfig.sub_scanlines must be >= 1, got {config.sub_scanlines}")
    if not config.chunk_length > 0:
        raise ValueError(f"MapConfig.chunk_length must be > 0 m, got {config.chunk_length}")


def _check_bounds(bounds) -> tuple[float, float, float, float]:
    try:
        x_min, x_max, y_min, y_max = (float(b) for b in bounds)
    except (TypeError, ValueError) as err:
        raise ValueError(f"bounds must be (x_min, x_max, y_min, y_max) in m, got {bounds!r}") from err
    if not all(math.isfinite(b) for b in (x_min, x_max, y_min, y_max)):
        raise ValueError(f"bounds must be finite, got {bounds!r}")
    if not (x_max > x_min and y_max > y_min):
        raise ValueError(f"bounds need x_max > x_min and y_max > y_min, got {bounds!r}")
    return x_min, x_max, y_min, y_max


def _check_marking(marking, index: int) -> tuple[np.ndarray, str]:
    if isinstance(marking, LaneMarking):
        points, kind = marking.points, marking.kind
    else:
        try:
            points, kind = marking
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"markings[{index}]: expected a LaneMarking or (points, kind), got {type(marking)}"
            ) from err
    if kind not in LINE_KINDS:
        raise ValueError(f"markings[{index}]: kind must be one of {LINE_KINDS}, got {kind!r}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
        raise ValueError(f"markings[{index}]: points must be (N >= 2, 2) in m, got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError(f"markings[{index}]: points contain NaN or inf")
    # Paint in the direction of increasing x so the dash phase counts from x = 0 along the road.
    if pts[-1, 0] < pts[0, 0]:
        pts = pts[::-1].copy()
    return pts, kind


def _check_polygon(polygon, index: int) -> np.ndarray:
    pts = np.asarray(polygon, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"drivable[{index}]: polygon must be (N, 2) in m, got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError(f"drivable[{index}]: polygon contains NaN or inf")
    if pts.shape[0] > 1 and np.array_equal(pts[0], pts[-1]):
        pts = pts[:-1]
    if pts.shape[0] < 3:
        raise ValueError(f"drivable[{index}]: polygon needs >= 3 distinct vertices, got {pts.shape[0]}")
    x, y = pts[:, 0], pts[:, 1]
    area2 = float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
    if area2 == 0.0:
        raise ValueError(f"drivable[{index}]: polygon has zero area")
    # Counter-clockwise for all, so that the union is where the winding number is positive.
    return pts if area2 > 0 else pts[::-1].copy()


def _box_taps(factor: int) -> np.ndarray:
    """Weights of a box of width `factor` cells centred on a cell centre, on piecewise-constant cells.

    Even factors give half weights at both ends (4 -> [.5, 1, 1, 1, .5] / 4); the weights sum to 1.
    """
    half = factor / 2.0
    m = np.arange(-factor, factor + 1, dtype=np.float64)
    w = np.clip(np.minimum(m + 0.5, half) - np.maximum(m - 0.5, -half), 0.0, None) / factor
    return w[w > 0]


def _dash_cumulative(s: np.ndarray, dash: float, gap: float) -> np.ndarray:
    """Painted length of a dashed line between arc length 0 and s (painted where s mod period < dash)."""
    period = dash + gap
    return np.floor(s / period) * dash + np.minimum(np.mod(s, period), dash)


def _paint_polyline(
    acc: np.ndarray,
    points: np.ndarray,
    dashed: bool,
    x_min: float,
    y_min: float,
    cell: float,
    config: MapConfig,
) -> None:
    """Add a marking's exact per-cell area fraction to `acc` (H, W).

    Coverage of a cell = (lateral overlap of the cell's extent with the painted strip) x (painted length
    along the line within the cell's extent), both in units of the cell edge: exact for axis-aligned
    lines.  Consecutive pieces split the line into disjoint intervals, so their sum has no seams.
    """
    h, w = acc.shape
    half_w = config.line_width / 2.0
    s_start = points[0, 0]
    seg = np.diff(points, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    s_vertex = s_start + np.concatenate([[0.0], np.cumsum(lengths)])
    margin = half_w + cell
    for a, d, length, s_a in zip(points[:-1], seg, lengths, s_vertex[:-1], strict=True):
        if length <= 0.0:
            continue
        t = d / length
        nrm = np.array([-t[1], t[0]])
        pieces = max(1, int(math.ceil(length / config.chunk_length)))
        edges = np.linspace(0.0, length, pieces + 1)
        for t0, t1 in zip(edges[:-1], edges[1:], strict=True):
            p0, p1 = a + t * t0, a + t * t1
            k0 = max(int(math.floor((min(p0[0], p1[0]) - margin - x_min) / cell)), 0)
            k1 = min(int(math.ceil((max(p0[0], p1[0]) + margin - x_min) / cell)), w)
            r0 = max(int(math.floor((min(p0[1], p1[1]) - margin - y_min) / cell)), 0)
            r1 = min(int(math.ceil((max(p0[1], p1[1]) + margin - y_min) / cell)), h)
            if k1 <= k0 or r1 <= r0:
                continue
            xc = x_min + (np.arange(k0, k1) + 0.5) * cell - a[0]
            yc = y_min + (np.arange(r0, r1) + 0.5) * cell - a[1]
            along = yc[:, None] * t[1] + xc[None, :] * t[0]
            across = yc[:, None] * nrm[1] + xc[None, :] * nrm[0]
            lat = np.minimum(across + cell / 2, half_w) - np.maximum(across - cell / 2, -half_w)
            lo = np.maximum(along - cell / 2, t0)
            hi = np.minimum(along + cell / 2, t1)
            if dashed:
                hi = np.maximum(hi, lo)
                lon = _dash_cumulative(s_a + hi, config.dash_length, config.dash_gap)
                lon -= _dash_cumulative(s_a + lo, config.dash_length, config.dash_gap)
            else:
                lon = hi - lo
            acc[r0:r1, k0:k1] += np.clip(lat, 0.0, None) * np.clip(lon, 0.0, None) / (cell * cell)


def _fill_polygons(
    polys: list[np.ndarray], x_min: float, y_min: float, cell: float, h: int, w: int, sub: int
) -> np.ndarray:
    """Area coverage (H, W) of the union of counter-clockwise polygons on the fine grid.

    `sub` horizontal scan lines per cell row; on each, the inside intervals (winding number > 0, so
    shared edges of adjacent polygons leave no seam) cover cells with their exact horizontal overlap.
    """
    n_lines = h * sub
    lines, xs, dirs = [], [], []
    for pts in polys:
        q = np.roll(pts, -1, axis=0)
        ya, yb = pts[:, 1], q[:, 1]
        # Scan line k lies at y_min + (k + 0.5) cell / sub; an edge crosses those with y in
        # [min(ya, yb), max(ya, yb)) (half-open, so a vertex is counted once).
        lo = np.clip(np.ceil((np.minimum(ya, yb) - y_min) / cell * sub - 0.5), 0, n_lines)
        hi = np.clip(np.ceil((np.maximum(ya, yb) - y_min) / cell * sub - 0.5), 0, n_lines)
        counts = (hi - lo).astype(np.int64)
        if counts.sum() == 0:
            continue
        edge = np.repeat(np.arange(len(pts)), counts)
        first = np.repeat(np.cumsum(counts) - counts, counts)
        k = lo[edge].astype(np.int64) + np.arange(counts.sum()) - first
        y = y_min + (k + 0.5) * cell / sub
        xa, xb = pts[edge, 0], q[edge, 0]
        y0, y1 = ya[edge], yb[edge]
        xs.append(xa + (y - y0) * (xb - xa) / (y1 - y0))
        # Sweeping +x on a counter-clockwise polygon, a downward edge enters it.
        dirs.append(np.where(y1 < y0, 1, -1))
        lines.append(k)
    cov = np.zeros((h, w), dtype=np.float64)
    if not lines:
        return cov
    line = np.concatenate(lines)
    x = np.concatenate(xs)
    direction = np.concatenate(dirs)
    order = np.lexsort((x, line))
    line, x, direction = line[order], x[order], direction[order]
    # Every scan line's directions sum to zero, so one running sum restarts at each line by itself.
    inside = np.cumsum(direction)[:-1] > 0
    a, b, row = x[:-1][inside], x[1:][inside], line[:-1][inside] // sub
    # Coverage of cell k by [a, b] is R_k(b) - R_k(a) with R_k(u) = clamp(u - k, 0, 1) (u in cells):
    # a step of height 1 below floor(u) (suffix sums) plus the fraction at floor(u).
    u = np.clip((np.concatenate([a, b]) - x_min) / cell, 0.0, w)
    weight = np.concatenate([-np.ones_like(a), np.ones_like(b)])
    rows = np.concatenate([row, row])
    i = np.minimum(np.floor(u).astype(np.int64), w)
    frac = u - i
    step = np.zeros((h, w + 1))
    part = np.zeros((h, w + 1))
    np.add.at(step, (rows, i), weight)
    np.add.at(part, (rows, i), weight * frac)
    below = np.cumsum(step[:, ::-1], axis=1)[:, ::-1]  # below[:, k] = sum of steps at i >= k
    cov = (below[:, 1:] + part[:, :w]) / sub
    return np.clip(cov, 0.0, 1.0)


# ----------------------------------------------------------------------------------------------
# Rendering (torch, batched)
# ----------------------------------------------------------------------------------------------


def _check_poses(centres: torch.Tensor, headings: torch.Tensor, what: str = "ego") -> int:
    if centres.ndim != 2 or centres.shape[1] != 2:
        raise ValueError(f"{what} centres must be (n, 2) [m], got {tuple(centres.shape)}")
    if headings.shape != centres.shape:
        raise ValueError(
            f"{what} headings must be (n, 2) like the centres {tuple(centres.shape)}, "
            f"got {tuple(headings.shape)}"
        )
    _check_unit(headings, f"{what} headings")
    return centres.shape[0]


def _check_unit(headings: torch.Tensor, what: str) -> None:
    if headings.numel() == 0:
        return
    err = (headings.square().sum(-1) - 1.0).abs().max()
    if not bool(err <= 2 * _HEADING_TOL):  # also catches NaN
        raise ValueError(f"{what} must be unit vectors (u_x, u_y); max | |u|^2 - 1 | = {float(err)}")


@torch.no_grad()
def render_static(static_map: StaticMap, centres: torch.Tensor, headings: torch.Tensor) -> torch.Tensor:
    """Lane markings and off-road as seen by each ego.

    centres (n, 2) [m] geometric centres, headings (n, 2) unit, world frame
    -> (n, 2, rows, cols) float in [0, 1]: [:, 0] lane markings, [:, 1] off-road.
    """
    _check_poses(centres, headings)
    raw = _sample_static(static_map.channels, static_map, centres, headings)
    return raw.transpose(0, 1).contiguous()


def _sample_static(
    channels: torch.Tensor, static_map: StaticMap, centres: torch.Tensor, headings: torch.Tensor
) -> torch.Tensor:
    """(2, n, rows, cols): `channels` (a map's, or its byte-ready copy) at each ego's pixel centres."""
    spec = static_map.spec
    n = centres.shape[0]
    h, w = channels.shape[1:]
    dtype, device = channels.dtype, channels.device
    if n == 0:
        return torch.empty((2, 0, spec.rows, spec.cols), dtype=dtype, device=device)
    centres = centres.to(dtype=dtype, device=device)
    headings = headings.to(dtype=dtype, device=device)
    # grid_sample's normalised coordinates (align_corners=False): -1 and +1 are the outer edges of the
    # first and last fine cells.  The grid is affine in (f_i, l_j): one batched matmul builds it.
    sx, sy = 2.0 / (w * static_map.cell), 2.0 / (h * static_map.cell)
    ux, uy = headings[:, 0], headings[:, 1]
    affine = torch.stack(
        [
            ux * sx,
            uy * sy,
            -uy * sx,
            ux * sy,
            (centres[:, 0] - static_map.origin[0]) * sx - 1.0,
            (centres[:, 1] - static_map.origin[1]) * sy - 1.0,
        ],
        dim=1,
    )  # (n, 6): the (3, 2) matrix A of each ego, row-major
    grid = affine @ static_map._grid_basis  # (n, rows * cols * 2)
    sampled = F.grid_sample(
        channels.unsqueeze(0),
        grid.view(1, n * spec.rows, spec.cols, 2),
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )
    return sampled.view(2, n, spec.rows, spec.cols)


def _splat_boxes(
    target: torch.Tensor,
    ego_stride: int,
    ego_idx: torch.Tensor,
    ego_centres: torch.Tensor,
    ego_headings: torch.Tensor,
    boxes: torch.Tensor,
    spec: RasterSpec,
    scale: float = 1.0,
) -> None:
    """Scatter-add `scale` x the coverage of K (ego, box) pairs into a flat raster buffer.

    target: flat float buffer; pixel (i, j) of ego e sits at e * ego_stride + i * cols + j.
    ego_idx (K,) long, ego_centres / ego_headings (K, 2) of each pair's ego, boxes (K, 6) world frame.
    Each pair is evaluated over a fixed window of rows x columns around it (no Python loop over
    vehicles); cars and long vehicles go in two groups with their own window sizes when that saves
    work, so that one truck does not make every car's window truck-sized.
    """
    n_pairs = ego_idx.numel()
    if n_pairs == 0:
        return
    rows, cols, p = spec.rows, spec.cols, spec.pixel
    dtype, device = target.dtype, target.device
    ego_centres = ego_centres.to(dtype=dtype, device=device)
    ego_headings = ego_headings.to(dtype=dtype, device=device)
    boxes = boxes.to(dtype=dtype, device=device)
    ex, ey = ego_headings[:, 0], ego_headings[:, 1]
    dx = boxes[:, 0] - ego_centres[:, 0]
    dy = boxes[:, 1] - ego_centres[:, 1]
    # The box centre in continuous pixel coordinates (row, col) and its heading in the ego frame.
    r_c = torch.addcmul(dx * ex, dy, ey).mul_(-1.0 / p).add_(rows / 2 - 0.5)
    c_c = torch.addcmul(dy * ex, dx, ey, value=-1.0).mul_(-1.0 / p).add_(cols / 2 - 0.5)
    cos = torch.addcmul(boxes[:, 2] * ex, boxes[:, 3], ey)
    sin = torch.addcmul(boxes[:, 3] * ex, boxes[:, 2], ey, value=-1.0)
    half_l = boxes[:, 4] * (0.5 / p)  # half extents in pixels
    half_w = boxes[:, 5] * (0.5 / p)
    # Along each box axis the coverage is a linear ramp of width `ramp` pixels (see the module
    # docstring: 1 for aligned boxes, where it is exact, sqrt(2) at 45 degrees), so it is zero beyond
    # ramp / 2 outside the box: that bounds the window.
    acos, asin = cos.abs(), sin.abs()
    ramp = (acos * asin).square_().mul_(4.0 * (_RAMP_45 - 1.0)).add_(1.0)
    reach_l = torch.add(half_l, ramp, alpha=0.5)
    reach_w = torch.add(half_w, ramp, alpha=0.5)
    ext_r = torch.addcmul(reach_l * acos, reach_w, asin)
    ext_c = torch.addcmul(reach_l * asin, reach_w, acos)
    r_lo = torch.sub(r_c, ext_r).ceil_().clamp_(min=0.0)
    c_lo = torch.sub(c_c, ext_c).ceil_().clamp_(min=0.0)
    n_rows = torch.add(r_c, ext_r).floor_().clamp_(max=rows - 1).sub_(r_lo).add_(1.0).clamp_(min=0.0)
    n_cols = torch.add(c_c, ext_c).floor_().clamp_(max=cols - 1).sub_(c_lo).add_(1.0).clamp_(min=0.0)
    # 1-D coverage along an axis, for a box of half size h and the ramp width r (pixels):
    #   clamp((h + r/2 - |d|) / r, 0, s) = s * clamp((h + r/2 - |d|) / (s r), 0, 1),  s = min(2h / r, 1)
    # (s < 1 only for boxes thinner than the ramp).  The factors s_l * s_w * scale go into the length
    # axis (clamped to [0, m] instead of [0, 1]); 1 / (s r) into each axis's offsets.
    sr_l = torch.minimum(half_l * 2.0, ramp)  # s_l * r
    sr_w = torch.minimum(half_w * 2.0, ramp)
    m = (sr_l * sr_w).div_(ramp.square()).mul_(scale)
    g_l = m / sr_l
    g_w = sr_w.reciprocal()
    geometry = torch.stack(
        [r_c, c_c, cos, sin, g_l, g_w, g_l * reach_l, g_w * reach_w, m, r_lo, c_lo]
    )  # (11, K)
    base = ego_idx.to(device) * ego_stride
    visible = (n_rows > 0) & (n_cols > 0)
    if n_pairs < _GROUP_MIN_PAIRS:
        stats = torch.stack([(n_rows * visible).max(), (n_cols * visible).max(), visible.sum().to(dtype)])
        h, w, k = (int(v) for v in stats.tolist())
        groups = [(visible, k, h, w)]
    else:
        long = visible & (n_rows > _SHORT_ROWS)
        short = visible & ~long
        stats = torch.stack(
            [
                (n_rows * short).max(),
                (n_cols * short).max(),
                (n_rows * long).max(),
                (n_cols * long).max(),
                short.sum().to(dtype),
                long.sum().to(dtype),
            ]
        )
        h_short, w_short, h_long, w_long, k_short, k_long = (int(v) for v in stats.tolist())
        one = (k_short + k_long) * max(h_short, h_long) * max(w_short, w_long)
        two = k_short * h_short * w_short + k_long * h_long * w_long
        if k_long == 0 or k_short == 0 or one < two + _GROUP_OVERHEAD:
            groups = [(visible, k_short + k_long, max(h_short, h_long), max(w_short, w_long))]
        else:
            groups = [(short, k_short, h_short, w_short), (long, k_long, h_long, w_long)]
    for mask, k, h, w in groups:
        if k == 0:
            continue
        if k == n_pairs:
            _splat_window(target, geometry, base, h, w, spec)
        else:
            sel = torch.nonzero(mask).flatten()
            _splat_window(target, geometry.index_select(1, sel), base[sel], h, w, spec)


_SHORT_ROWS = 12
"""Vehicles whose window spans more rows than this (longer than about 6.5 m) form their own group."""

_GROUP_OVERHEAD = 20_000
"""Pixel evaluations that a second group must save to be worth its fixed cost."""

_GROUP_MIN_PAIRS = 500
"""Below this many pairs one group is always cheapest (the bookkeeping would cost more)."""


def _splat_window(
    target: torch.Tensor, geometry: torch.Tensor, base: torch.Tensor, h: int, w: int, spec: RasterSpec
) -> None:
    """Evaluate K pairs over windows of h rows x w columns and scatter-add them (see `_splat_boxes`).

    The window starts at the pair's first covered row and column, moved back where it would leave
    the raster: every pixel it holds is a real pixel, and the coverage formula is exact everywhere,
    so nothing needs masking.  Pairs run along the last axis, so element-wise work is contiguous.
    """
    rows, cols = spec.rows, spec.cols
    r_c, c_c, cos, sin, g_l, g_w, o_l, o_w, m, r_lo, c_lo = geometry
    dtype, device = geometry.dtype, geometry.device
    r_start = torch.clamp(r_lo, max=rows - h)
    c_start = torch.clamp(c_lo, max=cols - w)
    # Pixel (r_start + q, c_start + k) lies (di, dj) = (r_c - r_start - q, c_c - c_start - k) pixels
    # (forward, left) from the box centre: along = di cos + dj sin, across = dj cos - di sin, affine
    # in q and k.
    di0 = r_c - r_start
    dj0 = c_c - c_start
    along0 = torch.addcmul(di0 * cos, dj0, sin).mul_(g_l)
    across0 = torch.addcmul(dj0 * cos, di0, sin, value=-1.0).mul_(g_w)
    q = torch.arange(h, dtype=dtype, device=device).view(h, 1, 1)
    k = torch.arange(w, dtype=dtype, device=device).view(1, w, 1)
    along = torch.addcmul(torch.addcmul(along0, q, g_l * cos, value=-1.0), k, g_l * sin, value=-1.0)
    across = torch.addcmul(torch.addcmul(across0, q, g_w * sin), k, g_w * cos, value=-1.0)
    cov = torch.sub(o_l, along.abs_(), out=along)  # (h, w, K)
    cov = torch.minimum(cov, m, out=cov).clamp_(min=0.0)
    cov.mul_(torch.sub(o_w, across.abs_(), out=across).clamp_(0.0, 1.0))
    first = base + r_start.long() * cols + c_start.long()
    window = (torch.arange(h, device=device) * cols).view(h, 1, 1) + torch.arange(w, device=device).view(
        1, w, 1
    )
    target.scatter_add_(0, torch.add(first, window).view(-1), cov.view(-1))


def _check_boxes(boxes: torch.Tensor, what: str) -> None:
    """Shape, finiteness, positive sizes and unit headings of (..., 6) boxes, with one sync."""
    if boxes.shape[-1] != len(BOX_FIELDS):
        raise ValueError(f"{what} must have {len(BOX_FIELDS)} columns {BOX_FIELDS}, got {boxes.shape}")
    if boxes.numel() == 0:
        return
    flat = boxes.reshape(-1, len(BOX_FIELDS))
    norm_err = flat[:, 2:4].square().sum(1).sub_(1.0).abs_()
    total, smallest, worst = torch.stack([flat.sum(), flat[:, 4:6].amin(), norm_err.amax()]).tolist()
    if math.isfinite(total) and smallest > 0 and worst <= 2 * _HEADING_TOL:
        return
    # Slow path: name the first offending row.
    bad_value = ~torch.isfinite(flat).all(1)
    if bool(bad_value.any()):
        row = int(torch.nonzero(bad_value)[0])
        raise ValueError(f"{what} row {row}: NaN or inf in {flat[row].tolist()}")
    bad_size = (flat[:, 4:6] <= 0).any(1)
    if bool(bad_size.any()):
        row = int(torch.nonzero(bad_size)[0])
        raise ValueError(f"{what} row {row}: length and width must be > 0 m, got {flat[row, 4:6].tolist()}")
    row = int(torch.argmax(norm_err))
    raise ValueError(
        f"{what} row {row}: headings must be unit vectors (u_x, u_y), got {flat[row, 2:4].tolist()}"
    )


@torch.no_grad()
def render_vehicles(
    centres: torch.Tensor,
    headings: torch.Tensor,
    boxes: torch.Tensor,
    mask: torch.Tensor | None = None,
    spec: RasterSpec = DEFAULT_SPEC,
) -> torch.Tensor:
    """Anti-aliased oriented boxes as seen by each ego.

    centres (n, 2) [m], headings (n, 2) unit: the egos (geometric centre, world frame).
    boxes (n, m, 6): per ego, m vehicles as BOX_FIELDS (world frame); mask (n, m) bool marks the real
    ones (padding rows are ignored and may hold anything).  -> (n, rows, cols) float coverage in [0, 1].
    Build boxes/mask from one world list of vehicles with `gather_neighbours`.
    """
    n = _check_poses(centres, headings)
    if boxes.ndim != 3 or boxes.shape[0] != n:
        raise ValueError(f"boxes must be (n={n}, m, 6), got {tuple(boxes.shape)}")
    if mask is None:
        mask = torch.ones(boxes.shape[:2], dtype=torch.bool, device=boxes.device)
    elif mask.shape != boxes.shape[:2]:
        raise ValueError(f"mask must be (n, m) = {tuple(boxes.shape[:2])}, got {tuple(mask.shape)}")
    ego_idx, slot = torch.nonzero(mask, as_tuple=True)
    flat = boxes[ego_idx, slot]
    _check_boxes(flat, "boxes")
    dtype = centres.dtype if centres.is_floating_point() else torch.float32
    out = torch.zeros((n, spec.rows, spec.cols), dtype=dtype, device=centres.device)
    stride = spec.rows * spec.cols
    _splat_boxes(out.view(-1), stride, ego_idx, centres[ego_idx], headings[ego_idx], flat, spec)
    return out.clamp_(max=1.0)


@functools.lru_cache(maxsize=16)
def _pixel_offsets(spec: RasterSpec, dtype: torch.dtype, device: torch.device):
    """`spec.pixel_offsets()` in pixels, cached (read-only): forward (rows,), left (cols,)."""
    forward, left = spec.pixel_offsets(dtype=dtype, device=device)
    return forward / spec.pixel, left / spec.pixel


@torch.no_grad()
def render_ego(lengths: torch.Tensor, widths: torch.Tensor, spec: RasterSpec = DEFAULT_SPEC):
    """The ego's own footprint: a box of length x width [m] centred in the raster, aligned with it.

    lengths (n,), widths (n,) [m] -> (n, rows, cols) float in [0, 1]: the coverage of `render_vehicles`,
    which for an aligned box is separable (exact per row times exact per column).
    """
    return _ego_footprint(lengths, widths, spec)


def _ego_footprint(lengths, widths, spec: RasterSpec, scale: float = 1.0, offset: float = 0.0):
    """scale * footprint + offset, (n, rows, cols)."""
    lengths = torch.as_tensor(lengths)
    widths = torch.as_tensor(widths, device=lengths.device)
    if lengths.ndim != 1 or widths.shape != lengths.shape:
        raise ValueError(
            f"lengths and widths must both be (n,), got {tuple(lengths.shape)}, {tuple(widths.shape)}"
        )
    dtype = lengths.dtype if lengths.is_floating_point() else torch.float32
    lengths, widths = lengths.to(dtype), widths.to(dtype)
    n = lengths.shape[0]
    out = torch.full((n, spec.rows, spec.cols), offset, dtype=dtype, device=lengths.device)
    if n == 0:
        return out
    if not bool(((lengths > 0) & (widths > 0)).all()):
        raise ValueError("ego lengths and widths must be > 0 m")
    # Only the band of rows the longest ego reaches is non-zero.
    centre = spec.rows // 2
    reach = min(int(math.ceil(float(lengths.max()) / (2 * spec.pixel) + 0.5)), centre + 1)
    band = slice(max(centre - reach, 0), min(centre + reach + 1, spec.rows))
    forward, left = _pixel_offsets(spec, dtype, lengths.device)
    along = _footprint(forward[band], lengths * (0.5 / spec.pixel)).mul_(scale)
    across = _footprint(left, widths * (0.5 / spec.pixel))
    torch.addcmul(out[:, band], along.unsqueeze(2), across.unsqueeze(1), out=out[:, band])
    return out


def _footprint(offsets: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Exact 1-D coverage (n, k) of pixels centred at offsets (k,) by [-half, half] (n,), in pixels."""
    half = half.unsqueeze(1)
    cov = torch.sub(half + 0.5, offsets.abs())
    return torch.minimum(cov, (2 * half).clamp_(max=1.0), out=cov).clamp_(min=0.0)


def _exclusion_tensor(exclude, n: int, device) -> torch.Tensor | None:
    """(n, k) long indices into the world vehicle list (-1 = none), or None."""
    if exclude is None:
        return None
    if isinstance(exclude, torch.Tensor):
        ex = exclude.to(device=device)
        if ex.is_floating_point() or ex.dtype == torch.bool:
            raise ValueError(f"exclude must hold integer vehicle indices, got dtype {ex.dtype}")
        ex = ex.long()
        if ex.ndim == 1:
            ex = ex.unsqueeze(1)
        if ex.ndim != 2 or ex.shape[0] != n:
            raise ValueError(f"exclude must be (n={n},) or (n, k), got {tuple(exclude.shape)}")
        return ex
    if len(exclude) != n:
        raise ValueError(f"exclude needs one entry per ego (n={n}), got {len(exclude)}")
    rows = [np.atleast_1d(np.asarray(e, dtype=np.int64)).tolist() for e in exclude]
    k = max((len(r) for r in rows), default=0)
    ex = torch.full((n, max(k, 1)), -1, dtype=torch.long)
    for e, r in enumerate(rows):
        ex[e, : len(r)] = torch.tensor(r, dtype=torch.long)
    return ex.to(device)


@torch.no_grad()
def select_neighbours(
    centres: torch.Tensor,
    headings: torch.Tensor,
    vehicles: torch.Tensor,
    exclude=None,
    spec: RasterSpec = DEFAULT_SPEC,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The (ego, vehicle) pairs worth rendering: every vehicle that may touch the ego's raster.

    centres (n, 2) [m], headings (n, 2) unit: the egos.  vehicles (V, 6): all vehicles in the world as
    BOX_FIELDS.  exclude: the vehicles each ego must not see (itself), as indices into `vehicles`:
    (n,) or (n, k) integer tensor with -1 for none, or a length-n sequence of index lists.
    -> (ego_idx (K,), vehicle_idx (K,)) long, ordered by ego then vehicle.

    A vehicle is kept when its bounding circle (half diagonal + one pixel, for the anti-aliased rim)
    reaches the raster's rectangle in the ego frame; this cull is conservative, so rendering the kept
    pairs equals rendering all vehicles.
    """
    n = _check_poses(centres, headings)
    if vehicles.ndim != 2:
        raise ValueError(f"vehicles must be (V, 6), got {tuple(vehicles.shape)}")
    _check_boxes(vehicles, "vehicles")
    return _select_pairs(centres, headings, vehicles, _exclusion_tensor(exclude, n, centres.device), spec)


def _select_pairs(centres, headings, vehicles, ex, spec: RasterSpec):
    """`select_neighbours` on checked input; ex (n, k) long or None."""
    n, v = centres.shape[0], vehicles.shape[0]
    if ex is not None and ex.numel() and int(ex.max()) >= v:
        raise ValueError(f"exclude holds index {int(ex.max())} but there are only {v} vehicles")
    dtype = centres.dtype
    veh = vehicles.to(dtype=dtype, device=centres.device)
    dx = veh[:, 0].unsqueeze(0) - centres[:, 0:1]  # (n, V)
    dy = veh[:, 1].unsqueeze(0) - centres[:, 1:2]
    ux, uy = headings[:, 0:1], headings[:, 1:2]
    reach = torch.hypot(veh[:, 4], veh[:, 5]).mul_(0.5).add_(spec.pixel)  # (V,)
    keep = torch.addcmul(dx * ux, dy, uy).abs_() <= reach + spec.length / 2
    keep &= torch.addcmul(dy * ux, dx, uy, value=-1.0).abs_() <= reach + spec.width / 2
    if ex is not None:
        # Route "-1" to a spare column so one scatter clears every excluded pair.
        padded = torch.cat([keep, torch.zeros((n, 1), dtype=torch.bool, device=keep.device)], 1)
        padded.scatter_(1, torch.where(ex < 0, v, ex), False)
        keep = padded[:, :v]
    ego_idx, veh_idx = torch.nonzero(keep, as_tuple=True)
    return ego_idx, veh_idx


@torch.no_grad()
def gather_neighbours(
    centres: torch.Tensor,
    headings: torch.Tensor,
    vehicles: torch.Tensor,
    exclude=None,
    spec: RasterSpec = DEFAULT_SPEC,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Padded per-ego neighbour boxes for `render_vehicles`, from one world list (see
    `select_neighbours` for the arguments).  -> boxes (n, m, 6), mask (n, m) bool, with m the largest
    neighbour count (at least 1); padding rows are zeros with mask False."""
    ego_idx, veh_idx = select_neighbours(centres, headings, vehicles, exclude, spec)
    n = centres.shape[0]
    counts = torch.bincount(ego_idx, minlength=n)
    m = max(int(counts.max()) if n else 0, 1)
    slot = torch.arange(len(ego_idx), device=ego_idx.device) - (torch.cumsum(counts, 0) - counts)[ego_idx]
    boxes = torch.zeros((n, m, vehicles.shape[1]), dtype=vehicles.dtype, device=vehicles.device)
    mask = torch.zeros((n, m), dtype=torch.bool, device=vehicles.device)
    boxes[ego_idx, slot] = vehicles[veh_idx]
    mask[ego_idx, slot] = True
    return boxes, mask


def to_uint8(x: torch.Tensor) -> torch.Tensor:
    """Float rasters in [0, 1] -> uint8, u8 = floor(255 x + 0.5) (values outside are clamped)."""
    return (x.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8)


class Rasteriser:
    """Full observations (n, 4, rows, cols): lanes, other vehicles, off-road, ego footprint.

    Holds the static map; each `render` call takes the egos' poses and sizes and one world list of
    all vehicles.  Egos are processed in chunks of `chunk` so that memory stays bounded for n in the
    thousands (and the working set stays in cache).  The last ego footprint channel is cached: an
    episode renders the same egos step after step.
    """

    def __init__(self, static_map: StaticMap, chunk: int = 512):
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        self.static_map = static_map
        self.spec = static_map.spec
        self.chunk = chunk
        self._ego_cache: tuple | None = None
        self._single: _SingleEgo | None = None

    def _footprint(self, lengths, widths, scale: float, offset: float) -> torch.Tensor:
        lengths = torch.as_tensor(lengths)
        widths = torch.as_tensor(widths)
        cache = self._ego_cache
        if (
            cache is not None
            and cache[2] == (scale, offset)
            and cache[0].shape == lengths.shape
            and cache[1].shape == widths.shape
            and torch.equal(cache[0], lengths)
            and torch.equal(cache[1], widths)
        ):
            return cache[3]
        footprint = _ego_footprint(lengths, widths, self.spec, scale, offset)
        self._ego_cache = (lengths.clone(), widths.clone(), (scale, offset), footprint)
        return footprint

    @torch.no_grad()
    def render(
        self,
        centres: torch.Tensor,
        headings: torch.Tensor,
        lengths: torch.Tensor,
        widths: torch.Tensor,
        vehicles: torch.Tensor,
        exclude=None,
        dtype: torch.dtype = torch.uint8,
    ) -> torch.Tensor:
        """Render n egos.

        centres (n, 2) [m] geometric centres, headings (n, 2) unit, lengths, widths (n,) [m] of the egos;
        vehicles (V, 6) all vehicles as BOX_FIELDS (world frame); exclude: what each ego must not see
        (itself) as indices into `vehicles` (see `select_neighbours`).
        -> (n, 4, rows, cols) on the map's device: uint8 or, for a float dtype, values in [0, 1].

        uint8 is floor(255 v + 0.5) of the float raster v, computed by sampling 255 v + 0.5 directly
        (`StaticMap.byte_ready`), so a value may differ by one count from `to_uint8` of the float
        output where 255 v lies within float rounding of a half.
        """
        n = _check_poses(centres, headings)
        if vehicles.ndim != 2:
            raise ValueError(f"vehicles must be (V, 6), got {tuple(vehicles.shape)}")
        _check_boxes(vehicles, "vehicles")
        byte = dtype == torch.uint8
        if not (byte or dtype.is_floating_point):
            raise ValueError(f"dtype must be torch.uint8 or a float dtype, got {dtype}")
        spec = self.spec
        smap = self.static_map
        device = smap.device
        scale, offset = (255.0, 0.5) if byte else (1.0, 0.0)
        channels = smap.byte_ready() if byte else smap.channels
        footprint = self._footprint(lengths, widths, scale, offset)
        if footprint.shape[0] != n:
            raise ValueError(f"lengths and widths must be (n={n},), got ({footprint.shape[0]},)")
        ex = _exclusion_tensor(exclude, n, centres.device)
        ego_idx, veh_idx = _select_pairs(centres, headings, vehicles, ex, spec)
        out = torch.empty((n, 4, spec.rows, spec.cols), dtype=dtype, device=device)
        out[:, CH_EGO] = footprint
        plane = spec.rows * spec.cols
        if n > self.chunk:
            edges = torch.arange(0, n + self.chunk, self.chunk, device=ego_idx.device)
            starts = torch.searchsorted(ego_idx, edges).tolist()
        else:
            starts = [0, len(ego_idx)]
        for c, e0 in enumerate(range(0, n, self.chunk)):
            e1 = min(e0 + self.chunk, n)
            raw = _sample_static(channels, smap, centres[e0:e1], headings[e0:e1])
            out[e0:e1, CH_LANES] = raw[0]
            out[e0:e1, CH_OFFROAD] = raw[1]
            cars = torch.full((e1 - e0, spec.rows, spec.cols), offset, dtype=channels.dtype, device=device)
            p0, p1 = starts[c], starts[c + 1]
            e = ego_idx[p0:p1]
            v = veh_idx[p0:p1]
            _splat_boxes(cars.view(-1), plane, e - e0, centres[e], headings[e], vehicles[v], spec, scale)
            out[e0:e1, CH_VEHICLES] = cars.clamp_(max=scale + offset)
        return out

    __call__ = render

    def render_single(
        self, centre, heading, length: float, width: float, vehicles: np.ndarray, exclude=None
    ) -> np.ndarray:
        """One ego's uint8 observation in NumPy: the co-simulation's per-step path.

        centre (2,) [m] geometric centre, heading (2,) unit (world frame), length, width [m] of the
        ego; vehicles (V, 6) float array of BOX_FIELDS, all vehicles of the world (the cull is
        built in); exclude: None, or the index (int, or a sequence; -1 = none) into `vehicles` of
        what the ego must not see (itself).  -> (4, rows, cols) uint8 np.ndarray.

        Equals `render` of the same (float32-rounded) inputs to within one count, where 255 v + 1/2
        lies within float rounding of an integer: the static channels are bilinear samples with
        grid_sample's convention, the vehicles `_splat_boxes`' coverage; the ego channel is exact.
        At n = 1 the torch path is dominated by per-op overhead (~0.7 ms); this one is ~4x faster
        (`bench_rasteriser`'s "ms_single_fast").  The map must live on the CPU or be copied there
        once (the first call builds the NumPy state).
        """
        if self._single is None:
            self._single = _SingleEgo(self.static_map)
        return self._single.render(centre, heading, length, width, vehicles, exclude)


class _SingleEgo:
    """`Rasteriser.render_single`: the same raster as `Rasteriser.render`, in NumPy for one ego.

    Holds a flat NumPy view of the map's byte-ready channels (shared with the torch tensor on CPU),
    the ego-frame pixel offsets in fine cells, and the last ego footprint.  Static channels: bilinear
    samples with grid_sample's convention (align_corners=False, border padding: cell k centred at
    origin + (k + 1/2) cell, coordinates clamped to the outer cells).  Vehicles: `_splat_window`'s
    coverage over one window size for all kept vehicles, summed with `np.bincount`.  Small scratch
    buffers are reused between calls: one instance serves one thread at a time.
    """

    def __init__(self, static_map: StaticMap):
        spec = static_map.spec
        byte = static_map.byte_ready().detach().to("cpu").contiguous()
        self._byte = byte  # keeps the memory that `flat` views alive
        h, w = byte.shape[1:]
        self.spec = spec
        self.flat = byte.numpy().reshape(2, -1)  # (2, H W) float32: channel, row (y) x column (x)
        self.shape = (h, w)
        self.origin = static_map.origin
        self.cell = static_map.cell
        forward, left = (t.numpy() for t in spec.pixel_offsets(dtype=torch.float64))
        plane = spec.rows * spec.cols
        # (3, rows * cols): forward and left offsets of each pixel centre [fine cells], and ones, so
        # that one (2, 3) @ (3, rows * cols) product gives the sampling coordinates.
        self.terms = np.stack(
            [np.repeat(forward, spec.cols) / self.cell, np.tile(left, spec.rows) / self.cell, np.ones(plane)]
        )
        self.clamp_hi = np.array([[w - 1.0], [h - 1.0]])
        self.corner_hi = np.array([[w - 2.0], [h - 2.0]])
        # Flat offsets of the 4 bilinear corners, (4, 1).
        self.corners = np.array([0, 1, w, w + 1])[:, None]
        # Largest extent [fine cells] of the view along its own axes, for the inside test.
        self.view_reach = (float(np.abs(forward).max()) / self.cell, float(np.abs(left).max()) / self.cell)
        # Cull bounds [pixels]: half the raster plus one pixel, beyond the box's half diagonal.
        self.cull = (spec.rows / 2 + 1.0, spec.cols / 2 + 1.0)
        self.sign_q = np.array([[-1.0], [1.0]])
        self._frame = np.zeros((6, 6))
        self._frame[4, 4] = self._frame[5, 5] = 0.5 / spec.pixel
        self._shift = np.zeros((2, 1))
        self._windows: dict[tuple[int, int], np.ndarray] = {}
        # [:, :, n_rows, n_cols]: the last window start (rows, columns) that stays on the raster.
        self.window_limit = np.stack(
            np.meshgrid(spec.rows - np.arange(spec.rows + 1.0), spec.cols - np.arange(spec.cols + 1.0),
                        indexing="ij")
        )[:, None]
        self.pixel_centre = np.array([[spec.rows / 2 - 0.5], [spec.cols / 2 - 0.5]])
        self.pixel_last = np.array([[spec.rows - 1.0], [spec.cols - 1.0]])
        # |forward| then |left| pixel offsets [pixels], float32 like `_ego_footprint`'s.
        self.abs_offsets32 = torch.cat(_pixel_offsets(spec, torch.float32, torch.device("cpu"))).abs().numpy()
        self.offsets_split = [spec.rows, spec.cols]
        self._ego_key: tuple[np.float32, np.float32] | None = None
        self._ego: np.ndarray | None = None

    def render(self, centre, heading, length, width, vehicles, exclude) -> np.ndarray:
        spec = self.spec
        pose = _check_ego_np(centre, heading, length, width)
        boxes = np.asarray(vehicles, dtype=np.float64)
        if boxes.ndim != 2 or boxes.shape[1] != len(BOX_FIELDS):
            raise ValueError(f"vehicles must be (V, {len(BOX_FIELDS)}) as {BOX_FIELDS}, got {boxes.shape}")
        out = np.empty((4, spec.rows, spec.cols), dtype=np.uint8)
        flat_out = out.reshape(4, -1)
        self._static(pose, flat_out)
        self._vehicles(pose, boxes, exclude, flat_out[CH_VEHICLES])
        out[CH_EGO] = self._footprint(length, width)
        return out

    def _static(self, pose: tuple[float, float, float, float], out: np.ndarray) -> None:
        """Lane markings and off-road at the pixel centres of the ego at pose (c_x, c_y, u_x, u_y)
        into out (4, rows * cols) uint8."""
        h, w = self.shape
        cx, cy, ux, uy = pose
        # Continuous fine-cell coordinates (x, y) of every pixel centre: grid_sample's unnormalised
        # coordinate is (world - origin) / cell - 1/2.
        x = (cx - self.origin[0]) / self.cell - 0.5
        y = (cy - self.origin[1]) / self.cell - 0.5
        g = np.array([[ux, -uy, x], [uy, ux, y]]) @ self.terms  # (2, P)
        # Border padding clamps to the outer cells, and the lower corner stops one short of the last
        # cell (where the fraction then is 1).  Both are no-ops when the whole view lies inside the
        # map, which a scalar bound on the view's extent tells cheaply.
        fx_reach, fy_reach = self.view_reach
        ex = abs(ux) * fx_reach + abs(uy) * fy_reach
        ey = abs(uy) * fx_reach + abs(ux) * fy_reach
        inside = ex + 1e-3 <= x <= w - 1 - 1e-3 - ex and ey + 1e-3 <= y <= h - 1 - 1e-3 - ey
        if not inside:
            np.maximum(g, 0.0, out=g)
            np.minimum(g, self.clamp_hi, out=g)
        g0 = np.floor(g)
        if not inside:
            np.minimum(g0, self.corner_hi, out=g0)
        fx, fy = np.subtract(g, g0, out=np.empty(g.shape, dtype=np.float32))  # in float64, then cast
        i0 = g0.astype(np.intp)
        first = i0[1] * w
        first += i0[0]
        v = self.flat.take(first + self.corners, axis=1)  # (2 channels, 4 corners, P) float32
        # Bilinear weights of the corners (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1).
        weight = np.empty((4, fx.size), dtype=np.float32)
        np.multiply(fx, fy, out=weight[3])
        np.subtract(fx, weight[3], out=weight[1])
        np.subtract(fy, weight[3], out=weight[2])
        np.subtract(1.0 - fx, weight[2], out=weight[0])
        v *= weight
        sample = v.sum(1)
        # Samples of 255 v + 1/2 (>= 1/2): truncation (the cast) is round-half-up.
        out[CH_LANES] = sample[0]
        out[CH_OFFROAD] = sample[1]

    def _vehicles(self, pose: tuple[float, float, float, float], boxes: np.ndarray, exclude,
                  out: np.ndarray) -> None:
        """Vehicle coverage, clamp(sum, 1), of all world boxes (V, 6) as seen by the ego at pose
        (c_x, c_y, u_x, u_y), into out (rows * cols,) uint8.

        `_splat_boxes`' coverage, factored: for a box at the continuous pixel position (r_c, c_c),
        (cos, sin) its heading in the ego frame, half sizes h = (h_l, h_w) and half ramp width
        rh = (1 + (sqrt(2) - 1) sin^2(2 phi)) / 2 [pixels], pixel (r, k), at (di, dj) = (r_c - r,
        c_c - k) from the box centre, is covered

            255 s_l s_w clamp((h_l + rh - |di cos + dj sin|) / (2 m_l), 0, 1)
                        clamp((h_w + rh - |dj cos - di sin|) / (2 m_w), 0, 1),

        m = min(h, rh), s = m / rh (1 unless the box is thinner than the ramp).  Every box is
        evaluated over one window of rows x columns, the largest that any visible box needs, moved
        back where it would leave the raster.
        """
        rows, cols = self.spec.rows, self.spec.cols
        cx, cy, ux, uy = pose
        # One product takes the boxes to the ego frame in pixels: rows 0, 1 the offsets of the box
        # centre from the ego's, in rows and columns (forward and left are -row and -column); rows 2,
        # 3 its heading's cos and sin to the ego; rows 4, 5 its half length and width.
        q = 1.0 / self.spec.pixel
        frame = self._frame  # zeros but for the entries set here and the constant half-size rows
        frame[0, 0] = frame[1, 1] = -ux * q
        frame[0, 1] = -uy * q
        frame[1, 0] = uy * q
        frame[2, 2] = frame[3, 3] = ux
        frame[2, 3] = uy
        frame[3, 2] = -uy
        local = frame @ boxes.T  # (6, V)
        _check_local_boxes(local, boxes)
        shift = self._shift
        shift[0, 0] = -(ux * cx + uy * cy) * q
        shift[1, 0] = (uy * cx - ux * cy) * q
        local[0:2] -= shift
        # `select_neighbours`' conservative cull: the bounding circle (half diagonal + 1 pixel) must
        # reach the raster's rectangle.
        dist = np.abs(local[0:2])
        dist -= np.hypot(local[4], local[5])
        keep = dist[0] <= self.cull[0]
        keep &= dist[1] <= self.cull[1]
        if exclude is not None:
            self._exclude(keep, exclude)
        kept = np.flatnonzero(keep)
        if kept.size == 0:
            out[:] = 0
            return
        local = local[:, kept]  # (6, K)
        centre = local[0:2] + self.pixel_centre  # (2, K): row, column
        trig = local[2:4]
        half = local[4:6]
        ab = np.abs(trig)
        rh = ab[0] * ab[1]
        rh *= rh
        rh *= 2.0 * (_RAMP_45 - 1.0)
        rh += 0.5
        reach = half + rh  # (2, K): along the box's length, across it
        ext = reach[0] * ab
        ext += reach[1] * ab[::-1]  # (2, K): half extents of the bounding box, rows and columns
        lo = np.ceil(centre - ext)
        np.maximum(lo, 0.0, out=lo)
        count = np.floor(centre + ext)
        np.minimum(count, self.pixel_last, out=count)
        count -= lo
        count += 1.0  # (2, K): rows, columns of each box's window
        # Boxes that miss the raster (the cull is conservative) evaluate to exactly 0 on any real
        # pixel; they only must not set the window size.
        count *= np.minimum(count[0], count[1]) > 0.0
        n_rows, n_cols = (int(v) for v in count.max(1).tolist())
        if n_rows == 0:
            out[:] = 0
            return
        mins = np.minimum(half, rh)  # (2, K): m
        gain = 0.5 / mins
        offset = gain * reach
        start = np.minimum(lo, self.window_limit[:, :, n_rows, n_cols])
        d0 = centre - start  # (2, K): box centre from the window's corner, in rows and columns
        # Window pixel (q, k) lies at (di, dj) = (d0_r - q, d0_c - k) from the box centre, so that
        # v = g (along, across), g = 1 / (2 m), is affine in (q, k): v = b + q a_q + k a_k.  With
        # o = g (h + rh), one batched product with the window's (1, q, k) evaluates o - v and o + v
        # (whose minimum is o - |v|) and the flat pixel indices; pairs run along the last axis.  (A
        # broadcast outer sum over short axes costs several times more in NumPy.)
        coef = np.empty((5, 3, kept.size))
        plus = coef[2:4]
        np.multiply(gain, trig * self.sign_q, out=plus[:, 1])  # a_q: (-g_l cos, g_w sin)
        np.multiply(gain, trig[::-1], out=plus[:, 2])
        plus[:, 2] *= -1.0  # a_k: (-g_l sin, -g_w cos)
        # b puts v = 0 at the box centre (q, k) = d0: b = -(d0_r a_q + d0_c a_k).
        minus = coef[0:2]
        np.multiply(plus[:, 1], d0[0], out=minus[:, 0])
        minus[:, 0] += plus[:, 2] * d0[1]  # -b
        np.negative(plus[:, 1:], out=minus[:, 1:])
        np.subtract(offset, minus[:, 0], out=plus[:, 0])  # o + v = (o + b) + q a_q + k a_k
        minus[:, 0] += offset  # o - v = (o - b) - q a_q - k a_k
        np.multiply(start[0], cols, out=coef[4, 0])
        coef[4, 0] += start[1]
        coef[4, 1] = cols
        coef[4, 2] = 1.0
        val = np.matmul(self._window_terms(n_rows, n_cols), coef.astype(np.float32))  # (5, M, K)
        cov = np.minimum(val[0:2], val[2:4])
        np.maximum(cov, 0.0, out=cov)
        np.minimum(cov, 1.0, out=cov)
        cov = np.multiply(cov[0], cov[1], out=cov[0])
        index = val[4].astype(np.intp)
        if half.min() < _RAMP_45 / 2:  # maybe thinner than the ramp (rh <= sqrt(2) / 2)
            s = mins / rh
            cov *= s[0] * s[1]
        cars = np.bincount(index.ravel(), weights=cov.ravel(), minlength=rows * cols)
        cars *= 255.0
        cars += 0.5
        np.minimum(cars, 255.5, out=cars)
        out[:] = cars

    def _window_terms(self, n_rows: int, n_cols: int) -> np.ndarray:
        """(n_rows * n_cols, 3) [1, q, k] of a window's pixels, row-major (cached per size)."""
        terms = self._windows.get((n_rows, n_cols))
        if terms is None:
            q, k = np.meshgrid(np.arange(n_rows, dtype=np.float64), np.arange(n_cols, dtype=np.float64),
                               indexing="ij")
            terms = np.stack([np.ones(q.size), q.ravel(), k.ravel()], axis=1).astype(np.float32)
            self._windows[(n_rows, n_cols)] = terms
        return terms

    @staticmethod
    def _exclude(keep: np.ndarray, exclude) -> None:
        """Clear `keep` (V,) at the excluded indices (int or integer sequence; -1 = none)."""
        if isinstance(exclude, (int, np.integer)) and not isinstance(exclude, bool):
            if -1 <= exclude < len(keep):
                if exclude >= 0:
                    keep[exclude] = False
                return
            ex = np.array([exclude])
        else:
            ex = np.asarray(exclude).reshape(-1)
            if ex.size == 0:
                return
            if ex.dtype.kind not in "iu":
                raise ValueError(f"exclude must hold integer vehicle indices, got dtype {ex.dtype}")
        if int(ex.max()) >= len(keep):
            raise ValueError(f"exclude holds index {int(ex.max())} but there are only {len(keep)} vehicles")
        keep[ex[ex >= 0]] = False

    def _footprint(self, length: float, width: float) -> np.ndarray:
        """(rows, cols) uint8 ego footprint, `_ego_footprint`'s float32 arithmetic (exact), cached."""
        key = (np.float32(length), np.float32(width))
        if key != self._ego_key:
            rows = self.spec.rows
            half = np.array(key, dtype=np.float32) * np.float32(0.5 / self.spec.pixel)
            half = half.repeat(self.offsets_split)  # (rows + cols,): the length's, then the width's
            # 1-D coverage of the pixels at |offsets| by [-half, half] [pixels], `_footprint`'s.
            cov = half + np.float32(0.5)
            cov -= self.abs_offsets32
            half += half
            np.minimum(half, np.float32(1.0), out=half)
            np.minimum(cov, half, out=cov)
            np.maximum(cov, np.float32(0.0), out=cov)
            cov[:rows] *= np.float32(255.0)
            byte = np.multiply.outer(cov[:rows], cov[rows:])
            byte += np.float32(0.5)
            self._ego = byte.astype(np.uint8)
            self._ego_key = key
        return self._ego


def _check_ego_np(centre, heading, length, width) -> tuple[float, float, float, float]:
    """(c_x, c_y, u_x, u_y) of one ego, checked (`_check_poses` for one ego, plus its size)."""
    c = np.asarray(centre, dtype=np.float64)
    u = np.asarray(heading, dtype=np.float64)
    if c.shape != (2,) or u.shape != (2,):
        raise ValueError(f"ego centre and heading must be (2,), got {c.shape} and {u.shape}")
    cx, cy = c.tolist()
    ux, uy = u.tolist()
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise ValueError(f"ego centre must be finite, got {[cx, cy]}")
    if not abs(ux * ux + uy * uy - 1.0) <= 2 * _HEADING_TOL:  # also catches NaN
        raise ValueError(f"ego heading must be a unit vector (u_x, u_y), got {[ux, uy]}")
    if not (length > 0 and width > 0 and math.isfinite(length) and math.isfinite(width)):
        raise ValueError(f"ego length and width must be finite and > 0 m, got {length}, {width}")
    return cx, cy, ux, uy


def _check_local_boxes(local: np.ndarray, boxes: np.ndarray) -> None:
    """`_check_boxes` of world boxes (V, 6) on their ego-frame image (6, V) from `_SingleEgo`, which
    holds the same information with contiguous rows: a NaN or inf anywhere in a box spreads to its
    whole column (0 * inf is NaN too), the half sizes are positive multiples of the sizes and the
    rotation keeps the headings' norms.  On failure, `_check_boxes`' message names the row."""
    if local.shape[1] == 0:
        return
    sq = np.einsum("ij,ij->j", local[2:4], local[2:4])
    if (
        math.isfinite(local.sum())
        and local[4:6].min() > 0
        and sq.min() >= 1.0 - 2 * _HEADING_TOL
        and sq.max() <= 1.0 + 2 * _HEADING_TOL
    ):
        return
    _check_boxes(torch.from_numpy(boxes), "vehicles")  # raises, naming the row
    raise ValueError("vehicles failed validation")  # unreachable unless the two checks disagree


# ----------------------------------------------------------------------------------------------
# Benchmark
# ----------------------------------------------------------------------------------------------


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
