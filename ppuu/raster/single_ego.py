"""The single-ego NumPy renderer of ppuu.raster (`_SingleEgo`, behind `Rasteriser.render_single`): the
co-simulation's per-step path, the same formulas as the batched torch renderer (ppuu.raster.torch_render)
with other float rounding (float64 coordinates): equal to it to within one count."""

from __future__ import annotations

import math

import numpy as np
import torch

from ppuu.raster.common import _HEADING_TOL, _RAMP_45, BOX_FIELDS, _check_boxes, _pixel_offsets
from ppuu.raster_spec import CH_EGO, CH_LANES, CH_OFFROAD, CH_VEHICLES
from ppuu.static_map import StaticMap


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
