"""Ego rasters from SUMO's state: the `RoadMap` rasterised once, vehicles from `VehicleStates`.

A thin feeder of ppuu.raster: it turns the road map into a `StaticMap` (lane markings and drivable area,
built once per net and cached) and SUMO's front-bumper positions into the rasteriser's geometric-centre
boxes.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from cosim.sim.network import RoadMap
from cosim.sim.sumo import VehicleStates
from ppuu.raster import Rasteriser, StaticMap

CULL_RADIUS = 50.0
"""Vehicles farther than this along x [m] cannot reach a raster (36.1 m + half a truck + heading slack)."""
MAP_MARGIN = 45.0
"""The static map covers the drivable area plus this margin [m]: an ego sees 36.1 m ahead and behind."""


def static_map_of(roadmap: RoadMap) -> StaticMap:
    """Rasterise the road map (about a second; do it once per process)."""
    x0, y0, x1, y1 = roadmap.bounds
    m = MAP_MARGIN
    return StaticMap.build([(mk.points, mk.kind) for mk in roadmap.markings], list(roadmap.drivable),
                           bounds=(x0 - m, x1 + m, y0 - m / 3, y1 + m / 3))


def boxes_of(states: VehicleStates) -> torch.Tensor:
    """(n, 6) float32 rasteriser boxes (centre x, y, heading, length, width) of SUMO vehicles."""
    if len(states) == 0:
        return torch.zeros((0, 6), dtype=torch.float32)
    arr = np.column_stack([states.centre, states.heading, states.length, states.width])
    return torch.from_numpy(arr.astype(np.float32))


class EgoRenderer:
    """Renders ego observations from SUMO's state."""

    def __init__(self, roadmap: RoadMap, static_map: StaticMap | None = None) -> None:
        self.roadmap = roadmap
        self.static_map = static_map if static_map is not None else static_map_of(roadmap)
        self.rasteriser = Rasteriser(self.static_map)

    def render(self, centres: np.ndarray, headings: np.ndarray, lengths: np.ndarray, widths: np.ndarray,
               others: VehicleStates, exclude=None) -> np.ndarray:
        """(n, 4, 117, 24) uint8 rasters of n agents (geometric centres (n, 2) [m], unit headings (n, 2),
        sizes (n,) [m]) among the vehicles `others`; exclude: None, or (n,) each agent's own index in
        `others` (-1: none), left out of its own view.

        One call for any n.  One agent (the ego alone, the replay step) takes the NumPy single-ego path,
        `Rasteriser.render_single` (~0.15 ms; the batched torch path costs ~0.7 ms of per-op overhead at
        n = 1); more take the batched torch path."""
        if len(centres) == 1:
            own = -1 if exclude is None else int(np.asarray(exclude).reshape(-1)[0])
            return self._render_single(centres[0], headings[0], float(lengths[0]), float(widths[0]), others,
                                       own)[None]
        if exclude is not None and not isinstance(exclude, torch.Tensor):
            exclude = torch.from_numpy(np.asarray(exclude, dtype=np.int64))
        out = self.rasteriser.render(
            torch.as_tensor(np.asarray(centres, dtype=np.float32)),
            torch.as_tensor(np.asarray(headings, dtype=np.float32)),
            torch.as_tensor(np.asarray(lengths, dtype=np.float32)),
            torch.as_tensor(np.asarray(widths, dtype=np.float32)),
            boxes_of(others), exclude=exclude,
        )
        return out.numpy()

    def _render_single(self, centre, heading, length: float, width: float, others: VehicleStates,
                       own: int) -> np.ndarray:
        """(4, 117, 24) uint8 raster of one agent among `others` but row `own` (-1: none)."""
        h = np.asarray(heading, dtype=np.float64)
        h = h / math.hypot(h[0], h[1])
        centre = np.asarray(centre, dtype=np.float64)
        if not len(others):
            return self.rasteriser.render_single(centre, h, length, width, np.zeros((0, 6)))
        c = others.centre
        # A cheap pre-cull along x (before gathering the boxes); render_single's own (exact) cull then
        # sees tens of vehicles.
        near = np.abs(c[:, 0] - centre[0]) < CULL_RADIUS
        if own >= 0:
            near[own] = False
        boxes = np.column_stack([c[near], others.heading[near], others.length[near], others.width[near]])
        return self.rasteriser.render_single(centre, h, length, width, boxes)


def raster_to_rgb(raster: np.ndarray, scale: int = 3) -> np.ndarray:
    """(4, 117, 24) uint8 raster -> (117*scale, 24*scale, 3) uint8 RGB image (row 0 ahead, at the top):
    channel c in colour c of lanes red, vehicles green, off-road blue, the ego white
    (`cosim.eval.video_frames.CHANNELS` names them)."""
    r = raster.astype(np.float32) / 255.0
    rgb = np.stack([r[0], r[1], r[2]], axis=-1)
    rgb = np.maximum(rgb, r[3][..., None])  # the ego in white
    img = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return img.repeat(scale, 0).repeat(scale, 1)
