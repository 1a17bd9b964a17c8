"""The batched torch renderer of ppuu.raster: static channels (`render_static`), vehicles
(`render_vehicles` and its splat kernels), neighbour selection and full observations (`Rasteriser`).
Geometry, anti-aliasing and determinism: the package docstring."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ppuu.raster.common import _RAMP_45, _check_boxes, _check_poses, _ego_footprint
from ppuu.raster.single_ego import _SingleEgo
from ppuu.raster_spec import CH_EGO, CH_LANES, CH_OFFROAD, CH_VEHICLES, DEFAULT_SPEC, RasterSpec
from ppuu.static_map import StaticMap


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
