"""Geometry of the ego-centred raster (DESIGN.md §4), shared by the renderer, the costs and the planners.

The raster is centred on the ego's geometric centre (rear-centre + length/2 along the heading) and
aligned with its heading: row 0 lies ahead, column 0 on the ego's left.  Pixel (i, j) has its centre at

    forward offset  f_i = (ROWS/2 - i - 0.5) * PIXEL      [m, + ahead]
    left offset     l_j = (COLS/2 - j - 0.5) * PIXEL      [m, + left]

so the middle row (58) and the boundary between columns 11 and 12 pass through the ego's centre.
Channels: 0 lane markings, 1 other vehicles, 2 off-road; channel 3 (policies only) the ego footprint.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

CH_LANES = 0
CH_VEHICLES = 1
CH_OFFROAD = 2
CH_EGO = 3

LANE_WIDTH = 3.7
"""Lane width [m] of I-80 and of the SUMO network (12 ft; PPUU's 24 px at its 0.154 m scale); the one
definition, used by the network, the costs and the synthetic training data."""


@dataclass(frozen=True)
class RasterSpec:
    """Size and resolution of the ego raster."""

    rows: int = 117
    """Pixels along the heading (row 0 ahead)."""
    cols: int = 24
    """Pixels across the heading (column 0 on the left)."""
    pixel: float = 0.617
    """Edge of one square pixel [m] (72.2 m x 14.8 m in all)."""

    @property
    def length(self) -> float:
        """Extent along the heading [m]."""
        return self.rows * self.pixel

    @property
    def width(self) -> float:
        """Extent across the heading [m]."""
        return self.cols * self.pixel

    def pixel_offsets(self, dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward and left offsets [m] of the pixel centres from the ego centre: (rows,), (cols,)."""
        i = torch.arange(self.rows, dtype=dtype, device=device)
        j = torch.arange(self.cols, dtype=dtype, device=device)
        forward = (self.rows / 2 - i - 0.5) * self.pixel
        left = (self.cols / 2 - j - 0.5) * self.pixel
        return forward, left


DEFAULT_SPEC = RasterSpec()
