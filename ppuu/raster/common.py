"""What both renderers of ppuu.raster use: the box layout, the input checks, the ego footprint and the
uint8 quantisation (geometry and conventions: the package docstring)."""

from __future__ import annotations

import functools
import math

import torch

from ppuu.raster_spec import DEFAULT_SPEC, RasterSpec

BOX_FIELDS = ("x", "y", "ux", "uy", "length", "width")
"""Columns of a vehicle box tensor (..., 6): geometric centre x, y [m], unit heading u_x, u_y (world
frame), length and width [m]."""

_HEADING_TOL = 1e-3
"""How far |u| may be from 1 before a heading is rejected (float32 round trips stay far below)."""

_RAMP_45 = math.sqrt(2.0)
"""Width [pixels] of the vehicles' anti-aliasing ramp for a box at 45 degrees to the ego."""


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


def to_uint8(x: torch.Tensor) -> torch.Tensor:
    """Float rasters in [0, 1] -> uint8, u8 = floor(255 x + 0.5) (values outside are clamped)."""
    return (x.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8)
