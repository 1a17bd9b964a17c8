"""The top-down view `cosim/I80-v0` renders (`cosim.runtime.env`, render_mode="rgb_array"):
`render_topdown`, the road around the ego from above, the road itself drawn once per road map.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ppuu.observation import CENTRE, REAR, shift

TOPDOWN_PX_PER_M = 5
"""Scale of the top-down view [px/m]."""
TOPDOWN_SIZE = (224, 512)
"""(rows, columns) of the top-down view [px]: 44.8 m across the road (all of it), 102.4 m along; both
multiples of 16, as video encoders like."""
TOPDOWN_COLOURS = {"offroad": (196, 212, 190), "road": (235, 235, 235), "marking": (89, 89, 89),
                   "other": (140, 140, 156), "ego": (255, 127, 14)}
"""RGB of the top-down view (the cars' are the video's: `cosim.eval.video_captions.CONTROLLER_COLOURS`)."""


@lru_cache(maxsize=4)
def _road_image(roadmap) -> tuple[np.ndarray, float, float]:
    """(image (rows, cols, 3) uint8 of the whole network at TOPDOWN_PX_PER_M, x of column 0's left edge,
    y of row 0's top edge [m]): drivable area, off-road and lane markings (dashed ones 3 m on, 9 m off).
    Drawn once per road map (about a second)."""
    ppm = TOPDOWN_PX_PER_M
    x0, y0, x1, y1 = (float(b) for b in roadmap.bounds)
    rows = TOPDOWN_SIZE[0]
    top = 0.5 * (y0 + y1) + rows / (2 * ppm)
    left = x0 - TOPDOWN_SIZE[1] / ppm
    cols = int(np.ceil((x1 - left) * ppm)) + TOPDOWN_SIZE[1]
    xs = left + (np.arange(cols) + 0.5) / ppm
    ys = top - (np.arange(rows) + 0.5) / ppm
    gx, gy = np.meshgrid(xs, ys)
    inside = np.asarray(roadmap.contains(np.stack([gx.ravel(), gy.ravel()], 1))).reshape(rows, cols)
    img = np.empty((rows, cols, 3), dtype=np.uint8)
    img[:] = TOPDOWN_COLOURS["offroad"]
    img[inside] = TOPDOWN_COLOURS["road"]
    for m in roadmap.markings:
        pts = np.asarray(m.points, float)
        seg = np.diff(pts, axis=0)
        lengths = np.hypot(seg[:, 0], seg[:, 1])
        s_start = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        for p, d, n, s0 in zip(pts[:-1], seg, lengths, s_start, strict=True):
            t = np.arange(0.0, n, 0.5 / ppm)
            if m.kind == "dashed":
                t = t[np.mod(s0 + t, 12.0) < 3.0]
            q = p + t[:, None] / max(n, 1e-9) * d
            c = np.floor((q[:, 0] - left) * ppm).astype(int)
            r = np.floor((top - q[:, 1]) * ppm).astype(int)
            ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
            img[r[ok], c[ok]] = TOPDOWN_COLOURS["marking"]
    return img, left, top


def _fill_box(img: np.ndarray, left: float, top: float, centre, heading, length: float, width: float,
              colour) -> None:
    """Paint the pixels of `img` (whose pixel (0, 0) has its top-left corner at x = left, y = top [m])
    whose centres lie in the box."""
    ppm = TOPDOWN_PX_PER_M
    reach = 0.5 * float(np.hypot(length, width))
    c0 = max(int(np.floor((centre[0] - reach - left) * ppm)), 0)
    c1 = min(int(np.ceil((centre[0] + reach - left) * ppm)), img.shape[1])
    r0 = max(int(np.floor((top - centre[1] - reach) * ppm)), 0)
    r1 = min(int(np.ceil((top - centre[1] + reach) * ppm)), img.shape[0])
    if c0 >= c1 or r0 >= r1:
        return
    px = left + (np.arange(c0, c1) + 0.5) / ppm - centre[0]
    py = top - (np.arange(r0, r1) + 0.5) / ppm - centre[1]
    gx, gy = np.meshgrid(px, py)
    along = gx * heading[0] + gy * heading[1]
    across = -gx * heading[1] + gy * heading[0]
    inside = (np.abs(along) <= 0.5 * length) & (np.abs(across) <= 0.5 * width)
    img[r0:r1, c0:c1][inside] = colour


def render_topdown(roadmap, obs) -> np.ndarray:
    """(224, 512, 3) uint8 RGB top-down view of agent 0 of a `ppuu.observation.Observation` and its
    neighbours (the vehicles within 60 m of the ego: all the view holds but for its far corners when the
    ego drives near an edge of the road): the whole width of the road, the ego in the middle of +-51.2 m
    along x, x to the right, y up, TOPDOWN_PX_PER_M pixels a metre."""
    road, left, top = _road_image(roadmap)
    ppm = TOPDOWN_PX_PER_M
    state = obs.states[0, -1]
    heading = np.asarray(state[2:4], float)
    length, width = float(obs.length[0]), float(obs.width[0])
    centre = shift(np.asarray(state[:2], float), heading, length, REAR, CENTRE)
    view_left = float(centre[0]) - 0.5 * TOPDOWN_SIZE[1] / ppm
    c0 = int(np.clip(round((view_left - left) * ppm), 0, road.shape[1] - TOPDOWN_SIZE[1]))
    img = road[:, c0 : c0 + TOPDOWN_SIZE[1]].copy()
    view_left = left + c0 / ppm
    nb = obs.neighbours
    for k in np.flatnonzero(np.asarray(nb.valid[0], bool)).tolist():
        _fill_box(img, view_left, top, nb.centre[0, k], nb.heading[0, k], float(nb.length[0, k]),
                  float(nb.width[0, k]), TOPDOWN_COLOURS["other"])
    _fill_box(img, view_left, top, centre, heading, length, width, TOPDOWN_COLOURS["ego"])
    return img
