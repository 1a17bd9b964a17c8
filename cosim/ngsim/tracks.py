"""NGSIM rows as per-vehicle tracks in SI units and the world frame (DESIGN.md §4): short gaps filled,
long ones split into segments (`separate_vehicles`), optional smoothing, headings from the front's
displacement, the rear-centre kinematic reference.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cosim.ngsim.schema import (
    _FIELDS,
    FOOT,
    FRAME_DT,
    FRAME_MS,
    I80_PLAUSIBILITY,
    MAX_FILL_FRAMES,
    NGSIM_DTYPE,
    SEGMENT_ID_STRIDE,
    Plausibility,
)
from cosim.ngsim.table import NgsimTable

MIN_DISPLACEMENT = 0.05
"""[m per frame] Below this the front moved too little to define a heading: the previous one is kept."""

INITIAL_HEADING_SPEED = 5 * FOOT
"""[m/s] The first heading is the first displacement faster than this (PPUU's 5 ft/s)."""


@dataclass(frozen=True, eq=False)
class VehicleTrack:
    """One vehicle's consecutive frames in SI units and the world frame (DESIGN.md §4).

    A vehicle whose frames have gaps that `to_tracks` does not fill gives one track per segment
    (`segment` 0, 1, ...); `separate_vehicles` gives the segments distinct ids.
    """

    vehicle_id: int
    """NGSIM Vehicle_ID (after `separate_vehicles`, + segment * `SEGMENT_ID_STRIDE`)."""
    segment: int
    """0 for the first run of frames of this vehicle, 1 for the run after the first unfilled gap, ..."""
    frames: np.ndarray
    """(T,) int64 Frame_IDs, consecutive (filled gaps included)."""
    time: np.ndarray
    """(T,) float64 [s] frame * 0.1."""
    front: np.ndarray
    """(T, 2) float64 [m] world front-bumper centre (x along the road, y left), smoothed if asked."""
    rear: np.ndarray
    """(T, 2) float64 [m] rear-end centre = front - length * heading (the kinematic reference)."""
    heading: np.ndarray
    """(T, 2) float64 unit heading, from the displacement of `front` (see `to_tracks`)."""
    speed: np.ndarray
    """(T,) float64 [m/s] |front[t+1] - front[t]| / 0.1, the last value repeated (the logged speed
    for a one-frame track)."""
    logged_speed: np.ndarray
    """(T,) float64 [m/s] NGSIM's v_Vel * 0.3048 (unsmoothed, as logged)."""
    length: float
    """[m] vehicle length (median of v_Length over the rows)."""
    width: float
    """[m] vehicle width (median of v_Width over the rows)."""
    v_class: int
    """1 motorcycle, 2 auto, 3 truck (the most common value over the rows)."""
    lane: np.ndarray
    """(T,) int64 NGSIM Lane_ID per frame."""
    filled: np.ndarray | None = None
    """(T,) bool: True at frames missing from the file that `to_tracks` interpolated (a gap of up to
    `MAX_FILL_FRAMES`); None (tracks built elsewhere) means none."""

    @property
    def ngsim_id(self) -> int:
        """The Vehicle_ID of the file (`vehicle_id` less a `separate_vehicles` offset)."""
        return self.vehicle_id % SEGMENT_ID_STRIDE

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def states(self) -> np.ndarray:
        """(T, 5) float64 kinematic states (rear x, rear y, u_x, u_y, speed) [m, m, -, -, m/s]."""
        return np.column_stack([self.rear, self.heading, self.speed])


def to_tracks(
    table: NgsimTable | np.ndarray,
    *,
    smoothing_window: int | None = None,
    max_fill_frames: int = MAX_FILL_FRAMES,
) -> list[VehicleTrack]:
    """Per-vehicle tracks in SI units and the world frame, sorted by (vehicle_id, segment).

    World position of the front: x = 0.3048 * Local_Y, y = -0.3048 * Local_X.

    Gaps in a vehicle's frames (a table read with on_error="skip" keeps them: a bad row dropped in
    the middle of a track, or an id that the file reuses for a later vehicle) are handled so that no
    vehicle silently vanishes:
    - a gap of at most `max_fill_frames` missing frames (default `MAX_FILL_FRAMES`, 1 s) across which
      the front moves plausibly (no faster than `Plausibility.max_implied_speed_ft_s`, no v_Vel
      change beyond `max_implied_accel_ft_s2`) is filled: the missing rows are linearly interpolated
      (integer fields such as Lane_ID repeat the row before), marked in `VehicleTrack.filled`.  A
      dropped row so costs that row only, not the smoothing window on both sides of it;
    - any other gap starts a new segment (`segment` 1, 2, ...).  Segments are separate vehicles: give
      them distinct ids with `separate_vehicles` before keying tracks by id.  max_fill_frames=0 fills
      nothing.

    smoothing_window k (PPUU's option, k = 15 there): Local_X and Local_Y are replaced by the
    forward-aligned rolling mean mean(rows t .. t+k-1) before conversion, so the last k-1 rows of
    each segment are dropped, and segments with fewer than k+1 rows are dropped altogether.

    Heading: the direction of front[t+1] - front[t].  Where the front moves less than
    `MIN_DISPLACEMENT` (0.05 m) in a frame the previous heading is kept; the last frame repeats the
    one before.  The first heading is the first displacement faster than 5 ft/s (else the first one
    of at least 0.05 m, else +x for a vehicle that never moves).  rear = front - length * heading.
    """
    if smoothing_window is not None:
        if isinstance(smoothing_window, bool) or not isinstance(smoothing_window, int | np.integer):
            raise TypeError(f"smoothing_window must be an int or None, got {smoothing_window!r}")
        if smoothing_window < 1:
            raise ValueError(f"smoothing_window must be >= 1, got {smoothing_window}")
    if isinstance(max_fill_frames, bool) or not isinstance(max_fill_frames, int | np.integer) or (
        max_fill_frames < 0
    ):
        raise ValueError(f"max_fill_frames must be an int >= 0, got {max_fill_frames!r}")
    rows = (table if isinstance(table, NgsimTable) else NgsimTable(table)).rows
    if len(rows) == 0:
        return []
    vid, fr = rows["vehicle_id"], rows["frame_id"]
    new_vehicle = vid[1:] != vid[:-1]
    if np.any(~new_vehicle & (fr[1:] == fr[:-1])):
        raise ValueError("the table holds duplicate (vehicle_id, frame_id) rows")
    gap = ~new_vehicle & (fr[1:] != fr[:-1] + 1)
    fill = gap & _fillable(rows, max_fill_frames)
    cuts = np.flatnonzero(new_vehicle | (gap & ~fill)) + 1
    bounds = np.r_[0, cuts, len(rows)]
    tracks = []
    segment = 0
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        segment = 0 if lo == 0 or vid[lo] != vid[lo - 1] else segment + 1
        seg, filled = rows[lo:hi], np.zeros(hi - lo, dtype=bool)
        if fill[lo : hi - 1].any():
            seg, filled = _fill_gaps(seg)
        track = _segment_track(seg, segment, smoothing_window, filled)
        if track is not None:
            tracks.append(track)
    return tracks


def _fillable(rows: np.ndarray, max_fill_frames: int, p: Plausibility = I80_PLAUSIBILITY) -> np.ndarray:
    """(N-1,) bool: may the step from row i to row i+1 (of one vehicle) be filled by interpolation?

    At most `max_fill_frames` frames missing, and the motion across the gap no faster and no more
    abrupt than `p` allows between consecutive frames (an id reused by another vehicle jumps)."""
    dt = np.diff(rows["frame_id"]) * FRAME_DT
    dx, dy = np.diff(rows["local_x"]), np.diff(rows["local_y"])
    fast = np.hypot(dx, dy) > p.max_implied_speed_ft_s * dt
    jerk = np.abs(np.diff(rows["v_vel"])) > p.max_implied_accel_ft_s2 * dt
    missing = np.diff(rows["frame_id"]) - 1
    return (missing >= 1) & (missing <= max_fill_frames) & ~fast & ~jerk


def _fill_gaps(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of one vehicle with gaps -> (rows at every frame from its first to its last, (T,) bool
    mask of the filled ones).

    Float fields are interpolated linearly in the frame number; integer fields repeat the row before
    the gap, except Global_Time, which keeps its clock (`FRAME_MS` per frame)."""
    fr = seg["frame_id"]
    frames = np.arange(fr[0], fr[-1] + 1)
    before = np.searchsorted(fr, frames, side="right") - 1
    out = seg[before]  # integer fields: the row before; floats are overwritten below
    for name in _FIELDS:
        if NGSIM_DTYPE[name].kind == "f":
            out[name] = np.interp(frames, fr, seg[name])
    out["frame_id"] = frames
    out["global_time"] = seg["global_time"][before] + FRAME_MS * (frames - fr[before])
    return out, frames != fr[before]


def separate_vehicles(tracks: list[VehicleTrack]) -> list[VehicleTrack]:
    """Tracks with one distinct id per vehicle: segment k >= 1 of NGSIM vehicle v becomes vehicle
    v + k * `SEGMENT_ID_STRIDE` (segment 0 keeps v; `VehicleTrack.ngsim_id` gives v back).

    A gap that `to_tracks` does not fill is an id reused for a later vehicle or a track lost for more
    than a second; either way each piece is a vehicle of its own.  The ids depend only on the file, so
    reruns and episode keys are stable.  Raises ValueError for an id outside [0, SEGMENT_ID_STRIDE)
    (a synthetic id could then collide with a real one).
    """
    out = []
    for t in tracks:
        if not 0 <= t.vehicle_id < SEGMENT_ID_STRIDE:
            raise ValueError(f"vehicle id {t.vehicle_id} outside [0, {SEGMENT_ID_STRIDE}): cannot give its "
                             "segments distinct ids")
        new_id = t.vehicle_id + t.segment * SEGMENT_ID_STRIDE
        out.append(t if t.segment == 0 else replace(t, vehicle_id=new_id))
    return out


def _segment_track(seg: np.ndarray, segment: int, k: int | None, filled: np.ndarray) -> VehicleTrack | None:
    local_x, local_y = seg["local_x"], seg["local_y"]
    n = len(seg)
    if k is not None:
        if n < k + 1:
            return None
        # Forward-aligned: entry t is the mean of rows t..t+k-1 (PPUU's rolling(k).shift(1-k)).
        local_x = np.lib.stride_tricks.sliding_window_view(local_x, k).mean(axis=1)
        local_y = np.lib.stride_tricks.sliding_window_view(local_y, k).mean(axis=1)
        n = len(local_x)
        seg, filled = seg[:n], filled[:n]
    front = np.column_stack([FOOT * local_y, -FOOT * local_x])
    length = FOOT * float(np.median(seg["v_length"]))
    heading, speed = _headings(front, FOOT * seg["v_vel"])
    classes, counts = np.unique(seg["v_class"], return_counts=True)
    return VehicleTrack(
        vehicle_id=int(seg["vehicle_id"][0]),
        segment=segment,
        frames=seg["frame_id"].copy(),
        time=seg["frame_id"] * FRAME_DT,
        front=front,
        rear=front - length * heading,
        heading=heading,
        speed=speed,
        logged_speed=FOOT * seg["v_vel"],
        length=length,
        width=FOOT * float(np.median(seg["v_width"])),
        v_class=int(classes[np.argmax(counts)]),
        lane=seg["lane_id"].copy(),
        filled=filled,
    )


def _headings(front: np.ndarray, logged_speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit headings (T, 2) and speeds (T,) [m/s] from front positions (T, 2) [m]."""
    n = len(front)
    if n == 1:
        # No displacement to measure: the log's speed, heading +x.
        return np.array([[1.0, 0.0]]), logged_speed.astype(np.float64).copy()
    step = np.diff(front, axis=0)  # (T-1, 2)
    dist = np.hypot(step[:, 0], step[:, 1])
    speed = np.r_[dist, dist[-1]] / FRAME_DT
    moving = dist >= MIN_DISPLACEMENT
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = step / dist[:, None]
    fast = np.flatnonzero(dist > INITIAL_HEADING_SPEED * FRAME_DT)
    if len(fast):
        initial = direction[fast[0]]
    elif moving.any():
        initial = direction[np.argmax(moving)]
    else:
        initial = np.array([1.0, 0.0])
    # h[0] = initial; h[t] = direction[t] where the car moved, else h[t-1]; h[T-1] = h[T-2].
    source = np.where(moving, np.arange(n - 1), -1)
    source[0] = -1
    source = np.maximum.accumulate(source)
    heading = np.where(source[:, None] >= 0, direction[np.maximum(source, 0)], initial)
    return np.vstack([heading, heading[-1:]]), speed
