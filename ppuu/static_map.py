"""The road for the ego-centred rasteriser (ppuu.raster): lane markings and the drivable area,
rasterised once per road onto a fine world grid and pre-filtered, so that an ego's static channels are
one bilinear sample per pixel.

World frame, pixel p = 0.617 m and channels as in ppuu.raster (DESIGN.md §4); every value is a
pixel's *area coverage* (ppuu.raster: anti-aliasing).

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

Use: `StaticMap.build(markings, drivable, bounds)` once per road, then `ppuu.raster.Rasteriser(map)`
(or `ppuu.raster.render_static`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ppuu.raster_spec import DEFAULT_SPEC, RasterSpec

LINE_KINDS = ("solid", "dashed")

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


def straight_road(lanes: int = 3, x_range: tuple[float, float] = (-50.0, 250.0), lane_width: float = 3.7,
                  dashed: bool = True, config: MapConfig | None = None) -> StaticMap:
    """A straight road along +x for tests, examples and scripted scenarios.

    Lanes k = 0..lanes-1 span y in [-(k+1) w, -k w] (w = lane_width [m], y = 0 the left edge, as on
    I-80); solid outer edges, dashed (or solid) lines between lanes; drivable y in [-lanes w, 0],
    painted 50 m beyond x_range [m] on both ends; the map covers x_range and 15 m beyond each edge.
    """
    x0, x1 = x_range
    edge = -lanes * lane_width
    marks = [LaneMarking(np.array([[x0 - 50, 0.0], [x1 + 50, 0.0]]), "solid")]
    for k in range(1, lanes):
        kind = "dashed" if dashed else "solid"
        marks.append(LaneMarking(np.array([[x0 - 50, -k * lane_width], [x1 + 50, -k * lane_width]]), kind))
    marks.append(LaneMarking(np.array([[x0 - 50, edge], [x1 + 50, edge]]), "solid"))
    road = np.array([[x0 - 50, edge], [x1 + 50, edge], [x1 + 50, 0.0], [x0 - 50, 0.0]])
    return StaticMap.build(marks, [road], (x0, x1, edge - 15.0, 15.0), config=config)
