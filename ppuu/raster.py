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

Speed: ppuu.raster_bench (`bench_rasteriser`, with the `jam_scene` it renders).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
import torch.nn.functional as F

from ppuu.raster_spec import CH_EGO, CH_LANES, CH_OFFROAD, CH_VEHICLES, DEFAULT_SPEC, RasterSpec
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

BOX_FIELDS = ("x", "y", "ux", "uy", "length", "width")
"""Columns of a vehicle box tensor (..., 6): geometric centre x, y [m], unit heading u_x, u_y (world
frame), length and width [m]."""

_HEADING_TOL = 1e-3
"""How far |u| may be from 1 before a heading is rejected (float32 round trips stay far below)."""

_RAMP_45 = math.sqrt(2.0)
"""Width [pixels] of the vehicles' anti-aliasing ramp for a box at 45 degrees to the ego."""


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


# ----------------------------------------------------------------------------------------------
# Rendering one ego (NumPy, the co-simulation's per-step path)
# ----------------------------------------------------------------------------------------------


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

