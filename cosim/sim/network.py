"""The I-80 road network: where its files are, and `RoadMap`, its geometry in the world frame (the nets are
built by `cosim.sim.net_build`; the geometry records are `cosim.sim.road_geometry`'s).

World frame = SUMO network coordinates (DESIGN.md §4): x along the highway [m], 0 at the study-area
entry; y to the left [m], 0 at the left edge of NGSIM lane 1 (HOV).  NGSIM lanes are numbered from the
left, 1..6 on the mainline and 7 for the on-ramp and the auxiliary lane it becomes; SUMO numbers lanes
from the right (index 0), so the mapping goes through the geometry, never through an index formula
(internal junction lanes have their own indices).

`RoadMap` holds what the renderer, the off-road test, the episode and replay need:

- `lanes`: every SUMO lane (internal junction lanes included) with its centre line and NGSIM number;
- `markings`: lane lines as world-frame polylines, solid or dashed;
- `drivable`: rectangles (one per straight piece of each lane) whose union is the drivable area;
- `locate` / `contains`: vectorised point queries against exactly those rectangles.

Each lane piece is the rectangle of half-width w/2 around one segment of the lane's centre line
(segments at an interior bend are lengthened by the miter overhang, so the bend leaves no gap).  On
this net every lane is straight except the ramp, whose one bend turns by 0.3°.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np

from cosim.errors import InputError
from cosim.sim.road_geometry import LaneInfo, Marking, _halfway, _join_polylines, _offset_polyline, _readonly
from ppuu.raster_spec import LANE_WIDTH

I80_DIR = Path(__file__).resolve().parents[1] / "sumo_nets" / "i80"
"""Plain-XML sources and built nets of the I-80 study area (package data: shipped in the wheel)."""
DEFAULT_NET = I80_DIR / "i80.net.xml"
"""The bundled I-80 net (no lane restrictions)."""
HOV_NET = I80_DIR / "i80_hov.net.xml"
"""The HOV variant: NGSIM lane 1 restricted to hov/bus/coach/motorcycle/emergency/authority."""

STUDY_AREA_X = (0.0, 503.0)
"""x extent of the NGSIM study area [m] (1650 ft), the nodes n_entry and n_exit."""
RAMP_LANE = 7
"""NGSIM Lane_ID of the on-ramp and of the auxiliary lane it becomes."""

HOV_LINE_KIND = "dashed"
"""Marking between NGSIM lanes 1 and 2.  The 2005 I-80 HOV lane was separated by a painted line, not a
barrier; without a survey of the paint we draw it like the other lane lines (dashed)."""

_ENTRY_NODE, _EXIT_NODE = "n_entry", "n_exit"
_CHUNK = 4096  # points per vectorised block in locate/contains: bounds the (n, segments) temporaries


class NetworkError(RuntimeError):
    """netconvert failed, or a net file / lane id / query is invalid."""


class NetFileError(NetworkError, InputError):
    """A net file that is missing, truncated or not a SUMO net: bad input (one line, exit 2), found before
    SUMO sees the file."""


BUILD_NET_HINT = ("rebuild the bundled nets with `python scripts/make_dataset.py build-net` "
                  "(installed: `i80-cosim make-dataset build-net`)")


# -- lanes ------------------------------------------------------------------------------------------


def _ngsim_lane_from_y(y: float, width: float = LANE_WIDTH) -> int:
    """NGSIM lane of a lateral position on this road: k = ceil(-y / w), anything right of lane 6 -> 7."""
    return int(min(RAMP_LANE, max(1, math.ceil(-y / width - 1e-9))))


# -- the road map ---------------------------------------------------------------------------------


class RoadMap:
    """Lanes, markings and drivable area of a SUMO net in the world frame, with point queries.

    Build with `RoadMap.load(net_file)` or `RoadMap.default()` (the bundled I-80 net, cached).
    Instances are immutable: every array is read-only.
    """

    def __init__(
        self,
        net_file: Path,
        lanes: tuple[LaneInfo, ...],
        x_range: tuple[float, float],
    ) -> None:
        self.net_file = net_file
        self.lanes = lanes
        """Every lane of the net, internal lanes included, in the order sumolib lists them."""
        self.x_range = x_range
        """(x_min, x_max) of the study area [m] (the n_entry / n_exit nodes; else the whole net)."""
        self._by_id = {lane.sumo_id: lane for lane in lanes}
        self._build_pieces()
        self.markings = self._build_markings()
        """Lane lines: road edges and gore edges solid, lines between lanes dashed."""
        corners = np.concatenate(self.drivable)
        self.bounds = (
            float(corners[:, 0].min()), float(corners[:, 1].min()),
            float(corners[:, 0].max()), float(corners[:, 1].max()),
        )
        """(x_min, y_min, x_max, y_max) of the whole drivable area [m]."""

    # -- construction ---------------------------------------------------------------------------

    @classmethod
    def load(cls, net_file: str | Path) -> RoadMap:
        """Read a .net.xml (internal lanes included).  Cached per file path and modification time."""
        path = Path(net_file).resolve()
        if not path.is_file():
            raise NetFileError(f"{net_file}: no such net file ({BUILD_NET_HINT})")
        st = path.stat()
        return _load_cached(str(path), st.st_mtime_ns, st.st_size)

    @classmethod
    def default(cls) -> RoadMap:
        """The bundled I-80 net (cosim/sumo_nets/i80/i80.net.xml)."""
        return cls.load(DEFAULT_NET)

    @classmethod
    def _from_file(cls, path: Path) -> RoadMap:
        import sumolib

        try:
            net = sumolib.net.readNet(str(path), withInternal=True)
        except Exception as exc:  # sumolib raises plain xml / attribute errors; a cut file is a parse error
            raise NetFileError(f"{path}: not a readable SUMO net (truncated?): {_one_line(exc)}; "
                               f"{BUILD_NET_HINT}") from exc
        lanes = []
        for edge in net.getEdges(withInternal=True):
            internal = edge.getFunction() == "internal"
            for lane in edge.getLanes():
                centre = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
                mid = _halfway(centre)
                width = float(lane.getWidth())
                lanes.append(
                    LaneInfo(
                        sumo_id=lane.getID(),
                        edge_id=edge.getID(),
                        index=int(lane.getIndex()),
                        ngsim_lane=_ngsim_lane_from_y(float(mid[1]), width),
                        centre=_readonly(centre),
                        width=width,
                        length=float(lane.getLength()),
                        internal=internal,
                        allow_hov_only=(not lane.allows("passenger")) and lane.allows("hov"),
                    )
                )
        if not lanes:
            raise NetFileError(f"{path}: the net has no lanes; {BUILD_NET_HINT}")
        nodes = {n.getID(): n for n in net.getNodes()}
        if _ENTRY_NODE in nodes and _EXIT_NODE in nodes:
            x_range = (float(nodes[_ENTRY_NODE].getCoord()[0]), float(nodes[_EXIT_NODE].getCoord()[0]))
        else:
            xmin, _, xmax, _ = net.getBoundary()
            x_range = (float(xmin), float(xmax))
        return cls(path, tuple(lanes), x_range)

    def _build_pieces(self) -> None:
        """One rectangle per centre-line segment: origin, unit direction, extent along, half-width."""
        p0, unit, lo, hi, half_w, owner = [], [], [], [], [], []
        # First and last direction of each lane, to find where one lane continues another.
        ends = []
        for lane in self.lanes:
            seg = np.diff(lane.centre, axis=0)
            seg_len = np.linalg.norm(seg, axis=1)
            ok = np.flatnonzero(seg_len > 1e-6)
            ends.append(None if len(ok) == 0 else (seg[ok[0]] / seg_len[ok[0]],
                                                   seg[ok[-1]] / seg_len[ok[-1]]))

        def overhang(u: np.ndarray, v: np.ndarray, width: float) -> float:
            # The miter overhang w/2 * tan(turn/2): lengthening both rectangles by it at a bend
            # leaves no notch on the outside of the bend.
            turn = math.acos(max(-1.0, min(1.0, float(u @ v))))
            return 0.5 * width * math.tan(0.5 * turn)

        def joint(k: int, at_start: bool, u: np.ndarray) -> float:
            # Largest overhang against the lanes that end where lane k starts (or start where it ends).
            point = self.lanes[k].centre[0 if at_start else -1]
            best = 0.0
            for m, other in enumerate(self.lanes):
                if m == k or ends[m] is None:
                    continue
                q = other.centre[-1 if at_start else 0]
                if np.hypot(*(q - point)) < 0.01:
                    v = ends[m][1] if at_start else ends[m][0]
                    best = max(best, overhang(u, v, self.lanes[k].width))
            return best

        for k, lane in enumerate(self.lanes):
            pts = lane.centre
            seg = np.diff(pts, axis=0)
            seg_len = np.linalg.norm(seg, axis=1)
            keep = np.flatnonzero(seg_len > 1e-6)  # zero-length junction lanes cover no area
            for j in keep:
                u = seg[j] / seg_len[j]
                ext = [0.0, 0.0]
                for side, nb in ((0, j - 1), (1, j + 1)):
                    if 0 <= nb < len(seg) and seg_len[nb] > 1e-6:  # a bend inside the lane
                        ext[side] = overhang(u, seg[nb] / seg_len[nb], lane.width)
                if j == keep[0]:  # where this lane continues another one
                    ext[0] = max(ext[0], joint(k, True, u))
                if j == keep[-1]:
                    ext[1] = max(ext[1], joint(k, False, u))
                p0.append(pts[j])
                unit.append(u)
                lo.append(-ext[0])
                hi.append(seg_len[j] + ext[1])
                half_w.append(0.5 * lane.width)
                owner.append(k)
        self._p0 = _readonly(np.array(p0))
        self._u = _readonly(np.array(unit))
        self._lo = _readonly(np.array(lo))
        self._hi = _readonly(np.array(hi))
        self._hw = _readonly(np.array(half_w))
        self._owner = np.array(owner, dtype=np.int64)
        self._owner.setflags(write=False)
        self._lane_ngsim = np.array([lane.ngsim_lane for lane in self.lanes], dtype=np.int64)
        # Prefer a normal lane over a junction lane where both cover a point (their seams).
        self._penalty = np.array([1e-6 if self.lanes[k].internal else 0.0 for k in owner])
        normal = np.stack([-self._u[:, 1], self._u[:, 0]], axis=1)
        start = self._p0 + self._lo[:, None] * self._u
        end = self._p0 + self._hi[:, None] * self._u
        hw = self._hw[:, None]
        self.drivable = tuple(
            _readonly(np.stack([s + h * n, e + h * n, e - h * n, s - h * n]))
            for s, e, n, h in zip(start, end, normal, hw, strict=True)
        )
        """Rectangles (4, 2) [m], corners counter-clockwise, one per straight piece of each lane
        (internal lanes included); their union is the drivable area."""

    def _build_markings(self) -> tuple[Marking, ...]:
        """Lane borders per edge, joined into continuous lines across junctions.

        Within an edge the border between lanes i and i+1 is dashed; an edge's outer borders are solid.
        That makes the gore edges (the ramp's left border and the mainline's right border before the
        gore) solid and the line between the auxiliary lane and lane 6 dashed.
        """
        pieces: list[tuple[np.ndarray, str]] = []
        edges: dict[str, list[LaneInfo]] = {}
        for lane in self.lanes:
            edges.setdefault(lane.edge_id, []).append(lane)
        for edge_lanes in edges.values():
            edge_lanes.sort(key=lambda lane: lane.index)
            for i, lane in enumerate(edge_lanes):
                pts = lane.centre
                if len(pts) < 2 or np.linalg.norm(pts[-1] - pts[0]) < 1e-6:
                    continue
                if i == 0:
                    pieces.append((_offset_polyline(pts, -0.5 * lane.width), "solid"))
                left = _offset_polyline(pts, 0.5 * lane.width)
                if i == len(edge_lanes) - 1:
                    pieces.append((left, "solid"))
                else:
                    kind = "dashed"
                    if lane.ngsim_lane == 2 and edge_lanes[i + 1].ngsim_lane == 1:
                        kind = HOV_LINE_KIND
                    pieces.append((left, kind))
        return tuple(Marking(_readonly(p), k) for p, k in _join_polylines(pieces))

    # -- queries --------------------------------------------------------------------------------

    def lane(self, sumo_id: str) -> LaneInfo:
        """The lane with this SUMO id."""
        try:
            return self._by_id[sumo_id]
        except KeyError:
            raise NetworkError(f"{self.net_file}: no lane {sumo_id!r}") from None

    def sumo_lane_to_ngsim(self, lane_id: str) -> int:
        """NGSIM Lane_ID (1..7) of a SUMO lane id."""
        return self.lane(lane_id).ngsim_lane

    def ngsim_to_sumo_lane(self, x: float, ngsim_lane: int) -> str:
        """SUMO lane id of NGSIM lane `ngsim_lane` at longitudinal position x [m].

        A normal lane is preferred over a junction lane at the seams.  Raises NetworkError where the
        road has no such lane at x (e.g. lane 7 past the lane drop).
        """
        best = None
        for lane in self.lanes:
            if lane.ngsim_lane != ngsim_lane:
                continue
            lo, hi = lane.x_extent
            if lo - 1e-9 <= x <= hi + 1e-9 and hi > lo:
                if not lane.internal:
                    return lane.sumo_id
                best = best or lane.sumo_id
        if best is None:
            raise NetworkError(f"{self.net_file}: no NGSIM lane {ngsim_lane} at x = {x:.2f} m")
        return best

    def _pieces_at(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each point: the covering piece with the smallest |lateral offset| (-1 if none), and
        the signed lateral offset [m] from that piece's centre line (+ left)."""
        d = pts[:, None, :] - self._p0[None]  # (n, S, 2)
        along = d[..., 0] * self._u[:, 0] + d[..., 1] * self._u[:, 1]
        lat = self._u[:, 0] * d[..., 1] - self._u[:, 1] * d[..., 0]
        inside = (along >= self._lo) & (along <= self._hi) & (np.abs(lat) <= self._hw)
        score = np.where(inside, np.abs(lat) + self._penalty, np.inf)
        best = np.argmin(score, axis=1)
        rows = np.arange(len(pts))
        hit = np.isfinite(score[rows, best])
        return np.where(hit, best, -1), lat[rows, best]

    def locate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """NGSIM lane, lateral offset and on-road flag of world-frame points.

        points (n, 2) [m] -> (ngsim_lane (n,) int64, 0 where off-road;
                              lateral_offset (n,) [m] from that lane's centre line, + left, NaN off-road;
                              on_road (n,) bool, identical to `contains(points)`).
        Where two lanes touch (a lane line) the nearer centre wins; ties go to the lane listed first.
        """
        pts = self._check_points(points)
        n = len(pts)
        lane = np.zeros(n, dtype=np.int64)
        offset = np.full(n, np.nan)
        for s in range(0, n, _CHUNK):
            piece, lat = self._pieces_at(pts[s : s + _CHUNK])
            hit = piece >= 0
            lane[s : s + _CHUNK][hit] = self._lane_ngsim[self._owner[piece[hit]]]
            offset[s : s + _CHUNK][hit] = lat[hit]
        return lane, offset, lane > 0

    def lane_frame(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lateral offset from the lane centre and the lane's direction at world-frame points.

        points (n, 2) [m] -> (offset (n,) [m, + left], 0 off-road; direction (n, 2) unit, the direction
        of travel of the lane piece the point is on, (1, 0) off-road).  One lookup for both.
        """
        pts = self._check_points(points)
        offset = np.zeros(len(pts))
        direction = np.tile([1.0, 0.0], (len(pts), 1))
        for s in range(0, len(pts), _CHUNK):
            piece, lat = self._pieces_at(pts[s : s + _CHUNK])
            hit = piece >= 0
            offset[s : s + _CHUNK][hit] = lat[hit]
            direction[s : s + _CHUNK][hit] = self._u[piece[hit]]
        return offset, direction

    def locate_lanes(self, points: np.ndarray) -> list[str]:
        """SUMO lane id covering each point ("" off-road).  points (n, 2) [m]."""
        pts = self._check_points(points)
        out: list[str] = []
        for s in range(0, len(pts), _CHUNK):
            piece, _ = self._pieces_at(pts[s : s + _CHUNK])
            out += [self.lanes[self._owner[p]].sumo_id if p >= 0 else "" for p in piece]
        return out

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether each point (n, 2) [m] lies in the drivable area (the union of `drivable`). -> (n,)"""
        pts = self._check_points(points)
        out = np.zeros(len(pts), dtype=bool)
        for s in range(0, len(pts), _CHUNK):
            d = pts[s : s + _CHUNK, None, :] - self._p0[None]
            along = d[..., 0] * self._u[:, 0] + d[..., 1] * self._u[:, 1]
            lat = self._u[:, 0] * d[..., 1] - self._u[:, 1] * d[..., 0]
            out[s : s + _CHUNK] = (
                (along >= self._lo) & (along <= self._hi) & (np.abs(lat) <= self._hw)
            ).any(axis=1)
        return out

    def in_study_area(self, points: np.ndarray) -> np.ndarray:
        """Whether each point's x lies in `x_range` (inclusive). points (n, 2) [m] -> (n,) bool."""
        pts = self._check_points(points)
        return (pts[:, 0] >= self.x_range[0]) & (pts[:, 0] <= self.x_range[1])

    @staticmethod
    def _check_points(points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim == 1 and pts.shape == (2,):
            pts = pts[None]
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"points must have shape (n, 2), got {pts.shape}")
        return pts

    def __repr__(self) -> str:
        return (
            f"RoadMap({self.net_file.name}: {len(self.lanes)} lanes, {len(self.markings)} markings, "
            f"x_range={self.x_range})"
        )


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


@functools.lru_cache(maxsize=8)
def _load_cached(path: str, mtime_ns: int, size: int) -> RoadMap:
    del mtime_ns, size  # part of the cache key only: a rebuilt file is read again
    return RoadMap._from_file(Path(path))
