"""A dataset's scenes rendered on the fly from its stored vehicle boxes (vehicles-<slot>-*.npy, the layout
in ppuu.dataset's docstring), the PPUU costs read off them and the ego footprint channel.

The batched renderer of ppuu.raster on the stored boxes and static map, quantised to uint8 like the stored
frames: `cosim.learn.dataset_build` renders the stored frames with `render_scenes`, so the two are equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ppuu.costs import ppuu_cost
from ppuu.raster import render_ego, render_static, render_vehicles, to_uint8
from ppuu.raster_spec import DEFAULT_SPEC, RasterSpec
from ppuu.static_map import StaticMap

CULL_RADIUS = 50.0
"""Vehicles whose centre is farther than this along x or y [m] from an ego's centre cannot touch its
raster (36.1 m half length + half a 20 m truck + slack)."""


@dataclass(frozen=True)
class SlotVehicles:
    """Every logged vehicle of one slot, per frame: what the on-the-fly renderer draws."""

    first_frame: int
    """Log frame id of offsets[0]."""
    offsets: np.ndarray
    """(F + 1,) int64: the rows of frame first_frame + k are offsets[k] .. offsets[k + 1] - 1."""
    boxes: np.ndarray
    """(R, 7) float32: centre x, y [m], unit heading u_x, u_y, length, width [m], speed [m/s]."""
    ids: np.ndarray
    """(R,) int64 vehicle ids."""

    @property
    def n_frames(self) -> int:
        return len(self.offsets) - 1

    def rows(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) row ranges (n,) of log frames (n,); a ValueError names a frame outside the slot."""
        k = np.asarray(frames, dtype=np.int64) - self.first_frame
        if k.size and (k.min() < 0 or k.max() >= self.n_frames):
            bad = int(np.asarray(frames).ravel()[np.flatnonzero((k < 0) | (k >= self.n_frames))[0]])
            raise ValueError(f"frame {bad} outside the slot's frames {self.first_frame}.."
                             f"{self.first_frame + self.n_frames - 1}")
        return self.offsets[k], self.offsets[k + 1]

    def gather(self, frames: np.ndarray, exclude: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All vehicles of each requested frame but one: boxes (n, m, 7) float32 and mask (n, m) bool
        (False for padding and for the vehicle id `exclude` (n,) of that request)."""
        lo, hi = self.rows(frames)
        counts = hi - lo
        m = max(int(counts.max()) if len(counts) else 0, 1)
        idx = lo[:, None] + np.arange(m)[None, :]
        mask = np.arange(m)[None, :] < counts[:, None]
        idx = np.where(mask, idx, 0) if len(self.ids) else np.zeros_like(idx)
        if len(self.ids) == 0:
            return np.zeros((len(lo), m, 7), dtype=np.float32), np.zeros((len(lo), m), dtype=bool)
        mask &= self.ids[idx] != np.asarray(exclude, dtype=np.int64)[:, None]
        return np.asarray(self.boxes[idx]), mask


@torch.no_grad()
def render_boxes(static_map: StaticMap, centres: torch.Tensor, headings: torch.Tensor, boxes: torch.Tensor,
                 mask: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """uint8 frames (n, 3, rows, cols) of egos at geometric centres (n, 2) [m] with unit headings (n, 2),
    among boxes (n, m, >=6) (BOX_FIELDS first; mask (n, m) marks the real ones).  Boxes farther than
    CULL_RADIUS from an ego are dropped before rendering (they cannot reach its raster)."""
    n = centres.shape[0]
    spec = static_map.spec
    out = torch.empty((n, 3, spec.rows, spec.cols), dtype=torch.uint8)
    for a in range(0, n, chunk):
        b = min(a + chunk, n)
        c = centres[a:b].to(torch.float32)
        h = headings[a:b].to(torch.float32)
        bx = boxes[a:b, :, :6].to(torch.float32)
        mk = mask[a:b] & ((bx[..., 0] - c[:, None, 0]).abs() < CULL_RADIUS) \
            & ((bx[..., 1] - c[:, None, 1]).abs() < CULL_RADIUS)
        static = render_static(static_map, c, h)
        cars = render_vehicles(c, h, bx, mk, spec)
        out[a:b, 0] = to_uint8(static[:, 0])
        out[a:b, 1] = to_uint8(cars)
        out[a:b, 2] = to_uint8(static[:, 1])
    return out


def ego_centres(states: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Geometric centres (..., 2) of kinematic states (..., 5) (rear centre) of cars of lengths (...)."""
    return states[..., :2] + 0.5 * lengths[..., None] * states[..., 2:4]


def render_scenes(static_map: StaticMap, vehicles: SlotVehicles, frames: np.ndarray, states: torch.Tensor,
                  lengths: torch.Tensor, exclude: np.ndarray) -> torch.Tensor:
    """uint8 frames (n, 3, rows, cols) of egos in kinematic states (n, 5) (rear centre, float) of lengths
    (n,) [m] among the logged vehicles of log frames (n,) except vehicle ids `exclude` (n,)."""
    boxes, mask = vehicles.gather(frames, exclude)
    centres = ego_centres(states.to(torch.float64), lengths.to(torch.float64))
    return render_boxes(static_map, centres, states[:, 2:4].to(torch.float64), torch.from_numpy(boxes),
                        torch.from_numpy(mask))


def frame_costs(frames_u8: torch.Tensor, lengths: torch.Tensor, widths: torch.Tensor,
                speeds: torch.Tensor) -> torch.Tensor:
    """PPUU (proximity, lane, off-road) costs (n, 3) float32 of uint8 frames (n, 3, rows, cols) of egos of
    sizes (n,) [m] at speeds (n,) [m/s] (as cosim.runtime.world.World.step_costs: frames / 255)."""
    c = ppuu_cost(frames_u8.to(torch.float32).div_(255.0), lengths.to(torch.float32),
                  widths.to(torch.float32), speeds.to(torch.float32))
    return torch.stack([c["proximity"], c["lane"], c["offroad"]], dim=-1)


def ego_image(length: float, width: float, spec: RasterSpec = DEFAULT_SPEC) -> np.ndarray:
    """(rows, cols) uint8 ego footprint channel of a car of length x width [m]."""
    fp = render_ego(torch.tensor([float(length)]), torch.tensor([float(width)]), spec)
    return to_uint8(fp)[0].numpy()
