"""The observations of `cosim/I80-v0` (`cosim.runtime.env`) built from the co-simulation's
`ppuu.observation.Observation`: the vector (`vector_observation`, its entries named by `vector_features`)
and the stacked image (`image_observation`).
"""

from __future__ import annotations

import numpy as np

from cosim.runtime.env_config import SPEED_REF
from ppuu.kinematics import DT
from ppuu.observation import CENTRE, REAR, shift

VECTOR_BOUND = 10.0
"""Every entry of the vector observation is clipped to +-this (scaled entries are about +-1)."""
LANE_HALF_WIDTH = 1.85
"""[m]: half a 3.7 m lane, the scale of the lane offset in the vector observation."""


def vector_features(neighbours: int) -> tuple[str, ...]:
    """Names of the vector observation's entries (with `neighbours` nearest vehicles), in order, each
    with its scale: entry = quantity / scale."""
    ego = ("speed/30m/s", "accel/9m/s2", "yaw_rate/1rad/s", "lane_offset/1.85m", "lane_heading_error/0.5rad",
           "road_y/half_width", "road_x/length")
    per = ("present", "dx/50m", "dy/10m", "dvx/10m/s", "dvy/10m/s", "length/10m")
    return ego + tuple(f"n{k}.{p}" for k in range(neighbours) for p in per)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """Signed angle [rad] from unit vector a to unit vector b (+ counter-clockwise, i.e. left)."""
    return float(np.arctan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1]))


def vector_observation(obs, bounds, neighbours: int) -> np.ndarray:
    """The vector observation (7 + 6 * neighbours,) float32 of agent 0 of a `ppuu.observation.Observation`
    on a road of `bounds` (x0, y0, x1, y1) [m] (`vector_features` names the entries)."""
    states = obs.states[0]
    x, y, ux, uy, v = (float(s) for s in states[-1])
    u = np.array([ux, uy])
    prev = states[-2] if len(states) > 1 else states[-1]
    accel = (v - float(prev[4])) / DT
    yaw_rate = _angle(np.asarray(prev[2:4], float), u) / DT
    heading_error = _angle(np.asarray(obs.lane_heading[0], float), u)
    x0, y0, x1, y1 = bounds
    ego = [v / SPEED_REF, accel / 9.0, yaw_rate, float(obs.lane_offset[0]) / LANE_HALF_WIDTH,
           heading_error / 0.5, (y - 0.5 * (y0 + y1)) / (0.5 * (y1 - y0)), (x - x0) / (x1 - x0)]
    out = np.zeros(7 + 6 * neighbours)
    out[:7] = ego
    nb = obs.neighbours
    valid = np.asarray(nb.valid[0], bool)
    if neighbours and valid.any():
        centre = shift(np.array([x, y]), u, float(obs.length[0]), REAR, CENTRE)
        left = np.array([-uy, ux])
        d = np.asarray(nb.centre[0], float)[valid] - centre
        dx, dy = d @ u, d @ left
        vel = np.asarray(nb.heading[0], float)[valid] * np.asarray(nb.speed[0], float)[valid, None] - v * u
        order = np.argsort(dx * dx + dy * dy, kind="stable")[:neighbours]
        rows = np.stack([np.ones(len(order)), dx[order] / 50.0, dy[order] / 10.0, (vel[order] @ u) / 10.0,
                         (vel[order] @ left) / 10.0, np.asarray(nb.length[0], float)[valid][order] / 10.0], 1)
        out[7 : 7 + rows.size] = rows.ravel()
    return np.clip(out, -VECTOR_BOUND, VECTOR_BOUND).astype(np.float32)


def image_observation(rasters: np.ndarray, frames: int, stride: int, width: int) -> np.ndarray:
    """(4 * frames, 117, width) uint8: of the rasters (CONTEXT, 4, 117, 24) (oldest first) the last
    `frames`, `stride` apart, oldest first, stacked along the channels and padded with zero columns."""
    last = len(rasters) - 1
    picked = rasters[[last - stride * (frames - 1 - j) for j in range(frames)]]
    img = picked.reshape(frames * picked.shape[1], *picked.shape[2:])
    pad = (width - img.shape[-1]) // 2
    if pad:
        img = np.pad(img, ((0, 0), (0, 0), (pad, pad)))
    return np.ascontiguousarray(img)
