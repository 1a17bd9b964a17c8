"""The road's geometry as plain records, and the polyline arithmetic `cosim.sim.network.RoadMap` builds
them with: one SUMO lane (`LaneInfo`), one painted line (`Marking`); the point halfway along a polyline,
a polyline offset sideways (miter joins), and lane borders joined into continuous lines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class LaneInfo:
    """One SUMO lane in the world frame."""

    sumo_id: str
    """SUMO lane id, e.g. "main1_5" (internal junction lanes start with ':')."""
    edge_id: str
    """SUMO edge id."""
    index: int
    """SUMO lane index on its edge (0 = rightmost)."""
    ngsim_lane: int
    """NGSIM Lane_ID: 1 (leftmost, HOV) .. 6 on the mainline, 7 for the ramp and the auxiliary lane."""
    centre: np.ndarray
    """(N, 2) centre line [m], in the direction of travel."""
    width: float
    """Lane width [m]."""
    length: float
    """Lane length as SUMO reports it [m]."""
    internal: bool
    """True for junction-internal lanes."""
    allow_hov_only: bool
    """True if passenger cars may not use the lane but HOVs may (the HOV lane of i80_hov.net.xml)."""

    @property
    def x_extent(self) -> tuple[float, float]:
        """(min, max) x of the centre line [m]."""
        return float(self.centre[:, 0].min()), float(self.centre[:, 0].max())


@dataclass(frozen=True, eq=False)
class Marking:
    """One painted line."""

    points: np.ndarray
    """(N, 2) polyline [m], in the direction of travel."""
    kind: str
    """"solid" (road edges, gore edges) or "dashed" (between lanes)."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _halfway(points: np.ndarray) -> np.ndarray:
    """The point halfway along a polyline (N, 2) -> (2,)."""
    seg_len = np.linalg.norm(np.diff(points, axis=0), axis=1)
    total = seg_len.sum()
    if total <= 0.0:
        return points[0]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    j = min(int(np.searchsorted(cum, 0.5 * total, side="right")) - 1, len(seg_len) - 1)
    t = (0.5 * total - cum[j]) / seg_len[j] if seg_len[j] > 0 else 0.0
    return points[j] + t * (points[j + 1] - points[j])


def _offset_polyline(points: np.ndarray, d: float) -> np.ndarray:
    """The polyline shifted d metres to its left (miter joins).  points (N, 2) -> (N, 2)."""
    seg = np.diff(points, axis=0)
    seg_len = np.linalg.norm(seg, axis=1, keepdims=True)
    unit = seg / seg_len
    normal = np.stack([-unit[:, 1], unit[:, 0]], axis=1)  # left of the direction of travel
    out = np.empty_like(points)
    out[0] = points[0] + d * normal[0]
    out[-1] = points[-1] + d * normal[-1]
    for i in range(1, len(points) - 1):
        bis = normal[i - 1] + normal[i]
        bis /= np.linalg.norm(bis)
        out[i] = points[i] + bis * (d / float(bis @ normal[i]))
    return out


def _join_polylines(
    pieces: list[tuple[np.ndarray, str]], tol: float = 0.05
) -> list[tuple[np.ndarray, str]]:
    """Chain pieces of the same kind whose end meets another's start (within tol [m]) going the same
    way, then drop interior vertices that lie on a straight line."""
    pieces = list(pieces)
    merged = True
    while merged:
        merged = False
        for i, (a, ka) in enumerate(pieces):
            for j, (b, kb) in enumerate(pieces):
                if i == j or ka != kb or np.linalg.norm(a[-1] - b[0]) > tol:
                    continue
                da, db = a[-1] - a[-2], b[1] - b[0]
                cos = float(da @ db) / (np.linalg.norm(da) * np.linalg.norm(db))
                if cos < math.cos(math.radians(5.0)):
                    continue
                joined = np.concatenate([a[:-1], [(a[-1] + b[0]) / 2], b[1:]])
                pieces = [p for k, p in enumerate(pieces) if k not in (i, j)] + [(joined, ka)]
                merged = True
                break
            if merged:
                break
    out = []
    for pts, kind in pieces:
        keep = [0]
        for k in range(1, len(pts) - 1):
            u, v = pts[k] - pts[keep[-1]], pts[k + 1] - pts[k]
            if abs(u[0] * v[1] - u[1] * v[0]) > 1e-6 * np.linalg.norm(u) * np.linalg.norm(v) + 1e-9:
                keep.append(k)
        keep.append(len(pts) - 1)
        out.append((pts[keep], kind))
    # A stable order (by start x, then y) keeps rendering and tests independent of dict order.
    out.sort(key=lambda pk: (round(float(pk[0][0, 0]), 6), -round(float(pk[0][0, 1]), 6), pk[1]))
    return out
