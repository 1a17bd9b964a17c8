"""The NGSIM trajectory format: schema, validating reader, atomic writer, SI tracks.

The format
----------
An NGSIM I-80 slot file (``trajectories-0500-0515.txt``: 15 minutes, ~2,000 vehicles, ~1e6 rows) is
plain text, whitespace separated, without a header, one row per vehicle per frame, 18 columns:

    ==  ==============  =====================================================================
     1  Vehicle_ID      integer id, unique within the file
     2  Frame_ID        integer frame number; 10 Hz, so frame f is at f * 0.1 s
     3  Total_Frames    frames the vehicle appears in
     4  Global_Time     ms since the Unix epoch (int64)
     5  Local_X         lateral position [ft] from the left edge of the road
     6  Local_Y         longitudinal position [ft] in the direction of travel
     7  Global_X        state-plane easting [ft]
     8  Global_Y        state-plane northing [ft]
     9  v_Length        vehicle length [ft], > 0
    10  v_Width         vehicle width [ft], > 0
    11  v_Class         1 motorcycle, 2 auto, 3 truck
    12  v_Vel           speed [ft/s]
    13  v_Acc           acceleration [ft/s^2]
    14  Lane_ID         1..6 (1 = leftmost = HOV), 7 = on-ramp / auxiliary lane; 1..8 accepted
    15  Preceding       id of the vehicle ahead in the lane, 0 if none
    16  Following       id of the vehicle behind in the lane, 0 if none
    17  Space_Headway   front-to-front gap to the preceding vehicle [ft]
    18  Time_Headway    [s]; 9999.99 where there is no leader (accepted as is)
    ==  ==============  =====================================================================

Positions (Local_X, Local_Y) are the centre of the FRONT bumper.

The republished CSV (the open-data portal's "NGSIM Vehicle Trajectories") is read too: a header row,
comma separated, more columns (O_Zone, D_Zone, Int_ID, Section_ID, Direction, Movement, Location).
Columns are mapped by header name (case-insensitive, so ``v_length`` is ``v_Length``), extra columns
are ignored, and where there is a Location column only the rows of ``location`` (default "i-80";
compared ignoring case and punctuation, so "I80" matches) are kept.  The variant is detected from
the first line: a header is a first line with a non-numeric field, a comma in it makes it CSV.  Any
header (also on a whitespace file) maps columns by name.  Gzipped files are read transparently.
That CSV holds every recording period of a location in one file; vehicle ids and frame numbers
may repeat across periods, which reads as duplicate rows: select one period with ``time_range``.

Conventions
-----------
- ``NgsimTable.rows`` keeps the file's units (feet, ft/s, ms): it is the format, exactly.  SI units
  and the world frame appear only in `to_tracks` (DESIGN.md §4): world x = 0.3048 * Local_Y (along
  the road), world y = -0.3048 * Local_X (y to the left, 0 at the left edge of lane 1).
- Line numbers in errors are 1-based file lines; a header counts as line 1.
- Validation (each failure is a `NgsimFormatError` naming file, line and field): column count,
  numbers, finiteness, integers where integers are required, v_Length and v_Width > 0, Lane_ID in
  1..8, v_Class in 1..3, no duplicate (Vehicle_ID, Frame_ID) (the second occurrence is reported) and
  consecutive frames per vehicle (the first row after a gap is reported).  Plausibility
  (`Plausibility`, the I-80 study area by default; None turns it off): Local_X / Local_Y inside the
  study area with a margin, v_Vel and v_Acc in range, and between consecutive frames of a vehicle
  no jump faster than the speed limit and no v_Vel change beyond the acceleration limit (the later
  row of such a pair is reported).  A binary, non-text or corrupt gzip file is one error naming it.  With
  ``on_error="raise"`` the first offending line of the file is reported.  With ``on_error="skip"``
  bad rows are dropped and counted by reason (`SKIP_REASONS`); of duplicates that repeat a row
  exactly the first occurrence is kept, but duplicates with different values (two recordings in one
  file, e.g. two slot files concatenated) are refused in both modes, with the same message, since
  either choice would replay a silent mix.  A frame gap is not a bad row: the rows are kept, each gap
  is counted under "frame_gap".
- Gaps and tracks (what a researcher replaying the file expects: no logged car vanishes): `to_tracks`
  fills a gap of up to `MAX_FILL_FRAMES` (1 s) across which the motion is plausible by linear
  interpolation (a bad row dropped in a track costs that row, not the smoothing window around it);
  any other gap (an id reused for a later vehicle, a track lost longer) starts a new segment, and
  `separate_vehicles` makes each segment a vehicle of its own, id v + k * `SEGMENT_ID_STRIDE` for
  segment k >= 1 of NGSIM id v.  `cosim.world.World` replays every segment that way.
- Global_Time and Total_Frames are not used by the episode but are checked (`WARNING_REASONS`):
  Global_Time must follow one clock of `FRAME_MS` = 100 ms per frame, Total_Frames must be the
  vehicle's row count.  A mismatch is an `NgsimWarning` (file:line of the first offence, the count)
  in both modes, and is kept in `NgsimTable.notes`; it is not an error.
- Memory: before reading, `check_memory` compares the memory the read needs (`MEMORY_FACTOR` times
  the text plus `MEMORY_OVERHEAD`) with what the process can get (MemAvailable, the cgroup limit,
  ``ulimit -v``) and refuses a file too large with one line naming its size and what is available.
- `NgsimFormatError` is a `cosim.errors.InputError`: front ends print its one line and exit 2.
- The reader is vectorised (numpy's C `loadtxt` on ~4 MB blocks, parsed into one preallocated array;
  checks run on pieces of rows).  Only a block that fails to parse is re-read line by line in
  Python, to name the offending line.  A 1e6-row slot reads in ~2 s with a peak of ~2.4x its size.
- The writer writes the whitespace format atomically (a temp file beside the target, then
  `os.replace`), floats with 3 decimals as NGSIM does, integers as integers.  Values with more
  precision than 0.001 are rounded on writing, so read(write(read(f))) == read(f) holds exactly for
  files with at most 3 decimals (NGSIM's own, and everything `write_ngsim` writes).
"""

from __future__ import annotations

import csv
import gzip
import io
import os
import re
import resource
import stat
import tempfile
import warnings
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Literal

import numpy as np

from cosim.errors import InputError

FOOT = 0.3048
"""Metres per foot."""

FRAME_DT = 0.1
"""Seconds per NGSIM frame (10 Hz)."""

NGSIM_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
    "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding",
    "Following", "Space_Headway", "Time_Headway",
)  # fmt: skip
"""The 18 columns of the whitespace format, in file order, as NGSIM spells them."""

NGSIM_DTYPE = np.dtype(
    [
        ("vehicle_id", np.int64),
        ("frame_id", np.int64),
        ("total_frames", np.int64),
        ("global_time", np.int64),
        ("local_x", np.float64),
        ("local_y", np.float64),
        ("global_x", np.float64),
        ("global_y", np.float64),
        ("v_length", np.float64),
        ("v_width", np.float64),
        ("v_class", np.int64),
        ("v_vel", np.float64),
        ("v_acc", np.float64),
        ("lane_id", np.int64),
        ("preceding", np.int64),
        ("following", np.int64),
        ("space_headway", np.float64),
        ("time_headway", np.float64),
    ]
)
"""One NGSIM row, file units (ft, ft/s, ft/s^2, ms); field i is column `NGSIM_COLUMNS[i]`."""

LANE_IDS = (1, 8)
"""Inclusive range of accepted Lane_ID values (1..6 main lanes, 7 on-ramp, 8 seen in real data)."""

VEHICLE_CLASSES = {1: "motorcycle", 2: "auto", 3: "truck"}
"""v_Class codes."""

SKIP_REASONS: tuple[str, ...] = (
    "column_count", "non_numeric", "non_finite", "non_integer", "non_positive_size", "lane_id",
    "v_class", "out_of_area", "speed", "acceleration", "implied_speed", "implied_accel", "duplicate",
    "frame_gap",
)  # fmt: skip
"""Keys of `NgsimTable.skipped_reasons`.  All but "frame_gap" count dropped rows; "frame_gap" counts
gaps in a vehicle's frames, whose rows are kept (see `to_tracks`)."""


WARNING_REASONS: tuple[str, ...] = ("global_time", "total_frames")
"""Keys of `NgsimTable.notes`: fields that are checked but only warned about (the episode does not
use them): Global_Time off the 100 ms-per-frame clock, Total_Frames not the vehicle's row count."""

FRAME_MS = 100
"""Global_Time milliseconds per frame."""

MAX_FILL_FRAMES = 10
"""`to_tracks` fills a gap of up to this many missing frames (1 s) by interpolation, where the
vehicle's motion across it is plausible; a longer gap makes separate vehicles."""

SEGMENT_ID_STRIDE = 1_000_000
"""`separate_vehicles`: segment k >= 1 of NGSIM vehicle v becomes vehicle v + k * SEGMENT_ID_STRIDE
(NGSIM ids are far below it: I-80 slots have ~2,000-3,400 vehicles)."""


class NgsimWarning(UserWarning):
    """A warnings-only issue of an NGSIM file (one line: file:line, field, count)."""


@dataclass(frozen=True)
class Plausibility:
    """Ranges outside which a row cannot be a vehicle of the study area (a tracking glitch, a unit or
    column mix-up, a corrupt number such as Local_Y = 1e30).  Such rows are bad rows like any other:
    reported with file:line and field, dropped and counted with on_error="skip".

    The defaults are the I-80 study area (1650 ft long, 6 lanes and the ramp, ~85 ft wide) with a
    margin of about 100 m along and 10 m across, and limits no road vehicle reaches (61 m/s, 3 g);
    they are wide because real NGSIM positions are noisy.  Another site needs its own ranges.
    """

    local_x_ft: tuple[float, float] = (-30.0, 115.0)
    """Inclusive range of Local_X [ft] (lateral, from the left edge of the road)."""
    local_y_ft: tuple[float, float] = (-330.0, 1980.0)
    """Inclusive range of Local_Y [ft] (along the road, 0 at the study-area entry)."""
    max_speed_ft_s: float = 200.0
    """Largest v_Vel [ft/s] (61 m/s); v_Vel must also be >= 0."""
    max_accel_ft_s2: float = 100.0
    """Largest |v_Acc| [ft/s^2] (30 m/s^2; NGSIM's own values stay within 11.2)."""
    max_implied_speed_ft_s: float = 200.0
    """Largest front displacement between consecutive frames of a vehicle, per second [ft/s]."""
    max_implied_accel_ft_s2: float = 100.0
    """Largest |v_Vel change| between consecutive frames of a vehicle, per second [ft/s^2]."""


I80_PLAUSIBILITY = Plausibility()
"""The default of `read_ngsim` and the writers: the I-80 study area."""

MIN_DISPLACEMENT = 0.05
"""[m per frame] Below this the front moved too little to define a heading: the previous one is kept."""

INITIAL_HEADING_SPEED = 5 * FOOT
"""[m/s] The first heading is the first displacement faster than this (PPUU's 5 ft/s)."""

_FIELDS = NGSIM_DTYPE.names
_INT_COLS = np.array([i for i, n in enumerate(_FIELDS) if NGSIM_DTYPE[n].kind == "i"])
_SIZE_COLS = np.array([_FIELDS.index("v_length"), _FIELDS.index("v_width")])
_CLASS_COL = _FIELDS.index("v_class")
_LANE_COL = _FIELDS.index("lane_id")
_TIME_COL = _FIELDS.index("global_time")
_TOTAL_COL = _FIELDS.index("total_frames")
_X_COL, _Y_COL = _FIELDS.index("local_x"), _FIELDS.index("local_y")
_VEL_COL, _ACC_COL = _FIELDS.index("v_vel"), _FIELDS.index("v_acc")
_N_COLS = len(_FIELDS)
_MAX_EXACT_INT = 2.0**53  # integers beyond this do not survive a float64 parse
MEMORY_FACTOR = 3.0
"""Peak memory of `read_ngsim` per byte of text: measured 2.4 on a 120 MB, 1e6-row whitespace file (the
text and the (N, 18) float64 rows, 1.2x, while parsing; validation works in pieces) and 2.8 on the same
text gzipped (the compressed bytes too), rounded up.  `check_memory` refuses files whose need exceeds
what is available."""
MEMORY_OVERHEAD = 32 << 20
"""[bytes] Memory of a read beyond `MEMORY_FACTOR` times the text: the parser's per-block buffers
(measured ~21 MB on a 20 MB file, where the peak is 3.2 times the text)."""
_CHECK_ROWS = 1 << 16  # rows per piece of the vectorised checks (bounds their temporaries)
_BLOCK_BYTES = 4 << 20  # ~40k lines: big enough for loadtxt's speed, small for a slow re-read
# Row-check codes (index into this tuple); 0 means the row is fine.
_VALUE_REASONS = ("", "non_finite", "non_integer", "non_positive_size", "lane_id", "v_class", "out_of_area",
                  "speed", "acceleration", "implied_speed", "implied_accel")
_IMPLIED_SPEED, _IMPLIED_ACCEL = _VALUE_REASONS.index("implied_speed"), _VALUE_REASONS.index("implied_accel")
# Bytes that never occur in a text file (control characters other than tab, newlines, form feed); only
# the first 64 KB are scanned (enough for any binary format), later junk lines are ordinary bad rows.
_BINARY = re.compile(rb"[\x00-\x08\x0e-\x1f\x7f]")
_ARCHIVES = {b"PK\x03\x04": "zip", b"BZh": "bzip2", b"\xfd7zXZ\x00": "xz", b"\x28\xb5\x2f\xfd": "zstd",
             b"7z\xbc\xaf": "7z"}


class NgsimFormatError(InputError):
    """A malformed NGSIM file, pointing at the first offending place.

    ``str(err)`` reads like a compiler message:
    ``trajectories-0500-0515.txt:1234: field v_Length: must be positive, got -3.0``.
    """

    def __init__(
        self,
        path: str | os.PathLike | None,
        line: int | None,
        field: str | None,
        message: str,
        reason: str | None = None,
    ) -> None:
        super().__init__(path, line, field, message, reason)
        self.path = None if path is None else os.fspath(path)
        """The file as the caller named it."""
        self.line = line
        """1-based line of the file (a header is line 1), or None when the whole file is at fault."""
        self.field = field
        """NGSIM column name (e.g. "v_Length"), or None when no single field is at fault."""
        self.message = message
        """What is wrong, with the offending value."""
        self.reason = reason
        """One of `SKIP_REASONS` for row-level faults, else None."""

    def __str__(self) -> str:
        where = "<rows>" if self.path is None else self.path
        if self.line is not None:
            where = f"{where}:{self.line}"
        if self.field is not None:
            return f"{where}: field {self.field}: {self.message}"
        return f"{where}: {self.message}"


# --------------------------------------------------------------------------------------------------
# Tables


@dataclass(frozen=True, eq=False, repr=False)
class NgsimTable:
    """The rows of one NGSIM file, validated, in file units.

    Build one with `read_ngsim`, or directly from a structured array (coerced to `NGSIM_DTYPE` by
    field name and sorted by (vehicle_id, frame_id) on construction).
    """

    rows: np.ndarray
    """(N,) `NGSIM_DTYPE` rows sorted by (vehicle_id, frame_id); ft, ft/s, ft/s^2, ms."""
    path: str | None = None
    """The file the rows came from, as the caller named it; None for rows built in memory."""
    skipped: int = 0
    """Bad rows dropped with on_error="skip" (frame gaps are not counted here: their rows stay)."""
    skipped_reasons: dict[str, int] = field(default_factory=dict)
    """Reason (see `SKIP_REASONS`) -> count; only reasons that occurred.  "frame_gap" counts gaps."""
    skipped_examples: dict[str, str] = field(default_factory=dict)
    """Reason -> the full error message of its first occurrence in the file, to go and look."""
    lines: np.ndarray | None = None
    """(N,) int64 1-based source line of each row, aligned with `rows`; None for in-memory rows."""
    notes: dict[str, str] = field(default_factory=dict)
    """Reason (see `WARNING_REASONS`) -> one-line message of a warnings-only inconsistency of fields
    the episode does not use (also issued as an `NgsimWarning` by `read_ngsim`)."""

    def __post_init__(self) -> None:
        rows = _coerce_rows(self.rows)
        lines = None if self.lines is None else np.asarray(self.lines, dtype=np.int64)
        if lines is not None and lines.shape != rows.shape:
            raise ValueError(f"lines has shape {lines.shape}, rows {rows.shape}")
        if not _is_sorted(rows["vehicle_id"], rows["frame_id"]):
            order = np.lexsort((rows["frame_id"], rows["vehicle_id"]))
            rows = rows[order]
            lines = None if lines is None else lines[order]
        object.__setattr__(self, "rows", rows)
        object.__setattr__(self, "lines", lines)

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def n_rows(self) -> int:
        """Number of rows (vehicle-frames)."""
        return len(self.rows)

    @property
    def vehicle_ids(self) -> np.ndarray:
        """(V,) int64 sorted distinct vehicle ids."""
        vid = self.rows["vehicle_id"]
        if len(vid) == 0:
            return vid.copy()
        return vid[np.r_[True, vid[1:] != vid[:-1]]]

    @property
    def n_vehicles(self) -> int:
        """Number of distinct vehicle ids."""
        return len(self.vehicle_ids)

    @property
    def n_frames(self) -> int:
        """Number of distinct Frame_IDs (time steps at which at least one vehicle is logged)."""
        return len(np.unique(self.rows["frame_id"]))

    @property
    def frame_range(self) -> tuple[int, int] | None:
        """(first, last) Frame_ID, inclusive; None for an empty table."""
        if len(self.rows) == 0:
            return None
        fr = self.rows["frame_id"]
        return int(fr.min()), int(fr.max())

    @property
    def lanes(self) -> tuple[int, ...]:
        """Sorted Lane_IDs present."""
        return tuple(int(x) for x in np.unique(self.rows["lane_id"]))

    @property
    def n_gaps(self) -> int:
        """Number of gaps in vehicles' frame sequences (each splits a track in `to_tracks`)."""
        vid, fr = self.rows["vehicle_id"], self.rows["frame_id"]
        return int(np.count_nonzero((vid[1:] == vid[:-1]) & (fr[1:] != fr[:-1] + 1)))

    @property
    def slot(self) -> str | None:
        """The time slot in the file name ("0500-0515"), or None."""
        return None if self.path is None else slot_name(self.path)

    def vehicle(self, vehicle_id: int) -> np.ndarray:
        """(T,) rows of one vehicle in frame order (a view); empty if the id is absent."""
        vid = self.rows["vehicle_id"]
        lo, hi = np.searchsorted(vid, [vehicle_id, vehicle_id + 1])
        return self.rows[lo:hi]

    def __repr__(self) -> str:
        name = "<memory>" if self.path is None else os.path.basename(self.path)
        parts = [f"{self.n_rows:,} rows", f"{self.n_vehicles:,} vehicles"]
        if self.frame_range is not None:
            parts.append("frames {}..{}".format(*self.frame_range))
            parts.append("lanes " + ",".join(str(x) for x in self.lanes))
        if self.skipped_reasons:
            parts.append(f"skipped {self.skipped} {self.skipped_reasons}")
        return f"NgsimTable({name}: {', '.join(parts)})"


def _is_sorted(vid: np.ndarray, fr: np.ndarray) -> bool:
    """True if (vid, fr) pairs are non-decreasing lexicographically (a stable sort is a no-op)."""
    if len(vid) < 2:
        return True
    dv = np.diff(vid)
    return bool(np.all((dv > 0) | ((dv == 0) & (np.diff(fr) >= 0))))


def _coerce_rows(rows: np.ndarray) -> np.ndarray:
    """Rows as a 1-D `NGSIM_DTYPE` array, converting field by field by name."""
    rows = np.asarray(rows)
    if rows.ndim != 1:
        raise ValueError(f"rows must be 1-D, got shape {rows.shape}")
    if rows.dtype == NGSIM_DTYPE:
        return rows
    names = rows.dtype.names
    if names is None:
        raise TypeError(f"rows must be a structured array with the fields of NGSIM_DTYPE, got {rows.dtype}")
    missing = [n for n in _FIELDS if n not in names]
    if missing:
        raise TypeError(f"rows lack the NGSIM_DTYPE fields {missing}")
    out = np.empty(rows.shape, dtype=NGSIM_DTYPE)
    for name in _FIELDS:
        src = rows[name]
        if NGSIM_DTYPE[name].kind == "i" and src.dtype.kind == "f":
            # A silent float->int cast would truncate 3.7 to 3.
            if not np.all(np.isfinite(src) & (src == np.trunc(src))):
                raise ValueError(f"field {name}: must hold integers, got non-integer floats")
        out[name] = src
    return out


# --------------------------------------------------------------------------------------------------
# Reading


@dataclass(frozen=True)
class _Layout:
    """How the data lines of one file are laid out (from its first line)."""

    delimiter: str | None
    """"," for CSV, None for whitespace."""
    n_columns: int
    """Fields per data line."""
    usecols: tuple[int, ...]
    """File column of each `NGSIM_DTYPE` field, in dtype order."""
    location_col: int | None
    """File column of Location when it is to be filtered on, else None."""
    header: bool
    """Whether the first line is a header."""
    data_offset: int
    """Byte offset of the first data line."""
    first_line: int
    """1-based line number of the first data line."""


@dataclass
class _Parsed:
    """What the blocks of a file parsed into, before validation."""

    # One buffer for all rows, sized from the file's line count: blocks parse into it rather than into
    # a list of arrays whose concatenation would briefly hold every row twice (`MEMORY_FACTOR`).
    capacity: int
    values: np.ndarray = field(init=False)  # (capacity, 18) float64; rows [0, n) are filled
    lines: np.ndarray = field(init=False)  # (capacity,) int64
    n: int = 0
    errors: list[NgsimFormatError] = field(default_factory=list)  # token-level, in line order
    locations: Counter = field(default_factory=Counter)  # Location as written -> rows
    n_data_lines: int = 0  # non-blank lines after the header, whatever their location or fate

    def __post_init__(self) -> None:
        self.values = np.empty((self.capacity, _N_COLS), dtype=np.float64)
        self.lines = np.empty(self.capacity, dtype=np.int64)

    def add(self, values: np.ndarray, lines: np.ndarray) -> None:
        lo, hi = self.n, self.n + len(values)
        self.values[lo:hi], self.lines[lo:hi] = values, lines
        self.n = hi


def read_ngsim(
    path: str | os.PathLike,
    *,
    on_error: Literal["raise", "skip"] = "raise",
    location: str | None = "i-80",
    time_range: tuple[int, int] | None = None,
    plausibility: Plausibility | None = I80_PLAUSIBILITY,
) -> NgsimTable:
    """Read and validate an NGSIM trajectory file (whitespace or CSV variant, optionally gzipped).

    path: the file.  on_error: "raise" raises `NgsimFormatError` at the first offending line;
    "skip" drops bad rows and counts them in `NgsimTable.skipped_reasons` (frame gaps are counted
    but their rows kept).  location: where the file has a Location column, keep only its rows
    (case and punctuation ignored); None keeps all.  time_range: keep only rows with
    lo <= Global_Time < hi [ms], e.g. one 15-minute period of the portal CSV; None keeps all.
    Rows left out by location or time_range are not errors and are not counted.  plausibility:
    the ranges rows must lie in (`Plausibility`; None: no range checks).

    Returns the rows sorted by (vehicle_id, frame_id), in file units.  Raises `NgsimFormatError`
    also for an empty file, a header that lacks a column, or when no row is left.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    shown = os.fspath(path)
    check_memory(path)
    data = _read_bytes(path, shown)
    layout = _detect_layout(data, shown, location)
    parsed = _Parsed(data.count(b"\n", layout.data_offset) + 1)
    want = None if location is None else _norm_location(location)
    for block, first_line, n_newlines in _blocks(data, layout.data_offset, layout.first_line):
        if not _parse_block_fast(block, first_line, n_newlines, layout, want, parsed):
            _parse_block_slow(block, first_line, layout, want, parsed, shown)
    del data  # the text is parsed: free it before validation needs its temporaries

    values, lines = parsed.values[: parsed.n], parsed.lines[: parsed.n]
    parsed.values = parsed.lines = None  # only the views above hold the buffer (time_range may drop it)
    if time_range is not None:
        lo, hi = time_range
        gt = values[:, _TIME_COL]
        with np.errstate(invalid="ignore"):
            # A non-finite time cannot be placed: keep the row so that it is reported.
            inside = ~np.isfinite(gt) | ((gt >= lo) & (gt < hi))
        values, lines = values[inside], lines[inside]
    return _assemble(shown, values, lines, parsed, layout, on_error, location, time_range, plausibility)


def check_memory(path: str | os.PathLike) -> None:
    """Raise `NgsimFormatError` (one line: the file, its size, the memory needed and available) if
    reading `path` would need more memory than this process can get; nothing is read.

    The need is `MEMORY_FACTOR` times the text size (a gzip file's uncompressed size from its trailer)
    plus `MEMORY_OVERHEAD`.
    What is available is the least of /proc/meminfo's MemAvailable, the room left under the cgroup's
    memory limit (v2 memory.max, v1 memory.limit_in_bytes) and under the address-space rlimit; a limit
    that cannot be read is not one (no check on systems without any of them).
    """
    shown = os.fspath(path)
    try:
        size = _text_size(path)
    except OSError:
        return  # open() in the reader reports a missing or unreadable file
    need = int(MEMORY_FACTOR * size) + MEMORY_OVERHEAD
    have = available_memory()
    if have is not None and need > have[0]:
        raise NgsimFormatError(
            shown, None, None,
            f"too large to read here: {size / 1e9:.2f} GB of text needs about {need / 1e9:.1f} GB of "
            f"memory, {have[0] / 1e9:.1f} GB available ({have[1]}); split the file or free memory",
        )  # fmt: skip


def _text_size(path: str | os.PathLike) -> int:
    """Bytes of text in the file: its size, or for gzip the uncompressed size in the trailer (ISIZE,
    the size modulo 2**32: a result smaller than the file itself cannot be right and becomes 4x)."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        if f.read(2) != b"\x1f\x8b" or size < 20:
            return size
        f.seek(-4, os.SEEK_END)
        isize = int.from_bytes(f.read(4), "little")
    return isize if isize >= size else 4 * size


def available_memory() -> tuple[int, str] | None:
    """(bytes this process can still allocate, where the bound comes from), or None if unknown."""
    bounds: list[tuple[int, str]] = []

    def read_int(path: str) -> int | None:
        try:
            text = Path(path).read_text().strip()
        except OSError:
            return None
        return int(text) if text.isdigit() else None

    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                bounds.append((int(line.split()[1]) * 1024, "MemAvailable"))
    except (OSError, ValueError, IndexError):
        pass
    cgroup = "/sys/fs/cgroup"
    try:  # cgroup v2: "0::/path" in /proc/self/cgroup
        own = Path("/proc/self/cgroup").read_text().splitlines()
        rel = next(ln[3:] for ln in own if ln.startswith("0::"))
    except (OSError, StopIteration):
        rel = ""
    for d in dict.fromkeys([cgroup + rel.rstrip("/"), cgroup]):
        limit, used = read_int(f"{d}/memory.max"), read_int(f"{d}/memory.current")
        if limit is not None:
            bounds.append((limit - (used or 0), f"cgroup memory.max {limit / 2**30:.1f} GiB"))
            break
    else:
        limit = read_int(f"{cgroup}/memory/memory.limit_in_bytes")
        used = read_int(f"{cgroup}/memory/memory.usage_in_bytes")
        if limit is not None and limit < 1 << 60:  # v1 writes a huge number for "no limit"
            bounds.append((limit - (used or 0), f"cgroup memory limit {limit / 2**30:.1f} GiB"))
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        vm = 0
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("VmSize:"):
                    vm = int(line.split()[1]) * 1024
        except (OSError, ValueError, IndexError):
            pass
        bounds.append((soft - vm, f"ulimit -v {soft / 2**30:.1f} GiB"))
    return min(bounds) if bounds else None


def _read_bytes(path: str | os.PathLike, shown: str) -> bytes:
    with open(path, "rb") as f:
        data = f.read()
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (EOFError, OSError, zlib.error) as exc:  # cut short, or not really gzip
            raise NgsimFormatError(shown, None, None, f"corrupt or truncated gzip file ({exc})") from None
    if data[:3] == b"\xef\xbb\xbf":  # a UTF-8 byte-order mark from spreadsheet exports
        data = data[3:]
    for magic, kind in _ARCHIVES.items():
        if data.startswith(magic):
            raise NgsimFormatError(shown, None, None, f"a {kind} archive: unpack it (only gzip is read)")
    # Random bytes or another binary format: one clear line instead of a parser error deep inside.
    binary = _BINARY.search(data, 0, 1 << 16)
    if binary is not None:
        line = data.count(b"\n", 0, binary.start()) + 1
        raise NgsimFormatError(shown, line, None, f"binary data (byte 0x{data[binary.start()]:02x} at offset "
                                                  f"{binary.start()}), not an NGSIM text file")
    return data


def _norm_location(text: str) -> str:
    """ "I-80", "i80", ' "i-80" ' -> "i80"."""
    return "".join(ch for ch in text.lower() if ch.isalnum())


def _norm_name(name: str) -> str:
    """Header names compare without case and punctuation: "v_length", "V Length" -> "vlength"."""
    return "".join(ch for ch in name.lower() if ch.isalnum())


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return "_" not in token  # Python's float() accepts "1_000"; NGSIM does not mean that


def _detect_layout(data: bytes, shown: str, location: str | None) -> _Layout:
    """Find the first non-blank line and decide delimiter, header and column mapping from it."""
    pos, line_no = 0, 1
    while pos < len(data):
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end
        first = data[pos:end].decode("utf-8", errors="replace").strip()
        if first:
            break
        pos, line_no = end + 1, line_no + 1
    else:
        raise NgsimFormatError(shown, None, None, "file is empty")

    delimiter = "," if "," in first else None
    try:
        tokens = _split_line(first, delimiter)
    except csv.Error as exc:
        msg = f"unreadable first line ({exc}): {_clip(first)!r}"
        raise NgsimFormatError(shown, line_no, None, msg) from None
    header = not all(_is_number(t) for t in tokens)
    if not header:
        return _Layout(delimiter, _N_COLS, tuple(range(_N_COLS)), None, False, pos, line_no)

    names = [_norm_name(t) for t in tokens]
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        index.setdefault(name, i)
    if not any(_norm_name(col) in index for col in NGSIM_COLUMNS):
        # Not a header but a data line with a bad field: report it as such, on its line.
        return _Layout(delimiter, _N_COLS, tuple(range(_N_COLS)), None, False, pos, line_no)
    usecols = []
    for col in NGSIM_COLUMNS:
        if _norm_name(col) not in index:
            raise NgsimFormatError(
                shown, line_no, col, f"missing from the header (it has: {', '.join(tokens)})"
            )
        usecols.append(index[_norm_name(col)])
    location_col = index.get("location") if location is not None else None
    return _Layout(delimiter, len(names), tuple(usecols), location_col, True, end + 1, line_no + 1)


def _split_line(text: str, delimiter: str | None) -> list[str]:
    if delimiter is None:
        return text.split()
    return next(csv.reader([text]))


def _blocks(data: bytes, start: int, first_line: int) -> Iterator[tuple[bytes, int, int]]:
    """(block, line number of its first line, newlines in it): ~`_BLOCK_BYTES` pieces ending
    after a newline."""
    n = len(data)
    pos, line = start, first_line
    while pos < n:
        end = data.find(b"\n", min(pos + _BLOCK_BYTES, n - 1))
        end = n if end < 0 else end + 1
        block = data[pos:end]
        n_newlines = block.count(b"\n")
        yield block, line, n_newlines
        line += n_newlines
        pos = end


def _parse_block_fast(
    block: bytes,
    first_line: int,
    n_newlines: int,
    layout: _Layout,
    want: str | None,
    parsed: _Parsed,
) -> bool:
    """Parse a clean block with numpy's C reader; False if the block needs the line-by-line path.

    Clean means: no blank line (so row i is line first_line + i), every line the right number of
    columns, every used field a number.
    """
    n_lines = n_newlines + (0 if block.endswith(b"\n") else 1)
    csv_mode = layout.delimiter == ","
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data" on a blank block
            arr = np.loadtxt(
                io.BytesIO(block),
                dtype=np.float64,
                delimiter=layout.delimiter,
                usecols=layout.usecols if csv_mode else None,
                comments=None,
                ndmin=2,
                **({"quotechar": '"'} if csv_mode else {}),
            )
    except ValueError:
        return False
    if arr.shape[0] != n_lines:
        return False
    keep = None
    if csv_mode:
        # loadtxt with usecols does not check the column count: count the commas of each line.
        raw = np.frombuffer(block, dtype=np.uint8)
        ends = np.flatnonzero(raw == 10)
        if len(ends) < n_lines:
            ends = np.append(ends, len(raw))
        starts = np.r_[0, ends[:-1] + 1]
        commas = np.flatnonzero(raw == 44)
        c_lo = np.searchsorted(commas, starts)
        c_hi = np.searchsorted(commas, ends)
        if not np.all(c_hi - c_lo == layout.n_columns - 1):
            return False  # a short/long line or a quoted comma: let the csv module judge
        if layout.location_col is not None:
            k = layout.location_col
            f_lo = starts if k == 0 else commas[c_lo + k - 1] + 1
            f_hi = ends if k == layout.n_columns - 1 else commas[c_lo + k]
            keep = _location_mask(raw, f_lo, f_hi, want, parsed.locations)
    else:
        if arr.shape[1] != layout.n_columns:
            return False
        arr = arr[:, list(layout.usecols)] if layout.header else arr
    lines = np.arange(first_line, first_line + n_lines, dtype=np.int64)
    parsed.n_data_lines += n_lines
    if keep is not None:
        arr, lines = arr[keep], lines[keep]
    parsed.add(arr, lines)
    return True


def _location_mask(
    raw: np.ndarray, lo: np.ndarray, hi: np.ndarray, want: str | None, counts: Counter
) -> np.ndarray:
    """Rows whose Location field raw[lo:hi] matches `want`; counts each location as written."""
    width = 32
    length = hi - lo
    idx = lo[:, None] + np.arange(width)
    cells = raw[np.minimum(idx, len(raw) - 1)]
    cells[idx >= hi[:, None]] = 0
    too_long = length > width  # never a location name; keep them distinct from their prefix
    cells[too_long, -1] = 255
    keys, inverse = np.unique(np.ascontiguousarray(cells).view(f"V{width}").ravel(), return_inverse=True)
    n_per_key = np.bincount(inverse.ravel(), minlength=len(keys))
    match = np.zeros(len(keys), dtype=bool)
    for i, key in enumerate(keys):
        text = bytes(key).rstrip(b"\x00").decode("utf-8", errors="replace").strip().strip('"')
        counts[text] += int(n_per_key[i])
        match[i] = want is None or _norm_location(text) == want
    return match[inverse.ravel()]


def _parse_block_slow(
    block: bytes,
    first_line: int,
    layout: _Layout,
    want: str | None,
    parsed: _Parsed,
    shown: str,
) -> None:
    """Parse a block line by line, recording each line that does not tokenise as an error."""
    rows: list[list[float]] = []
    row_lines: list[int] = []
    for offset, raw in enumerate(block.split(b"\n")):
        text = raw.decode("utf-8", errors="replace").strip()
        if not text:
            continue
        parsed.n_data_lines += 1
        line = first_line + offset
        try:
            tokens = _split_line(text, layout.delimiter)
        except csv.Error as exc:  # e.g. a stray carriage return or NUL inside a CSV line
            msg = f"unreadable line ({exc}): {_clip(text)!r}"
            parsed.errors.append(NgsimFormatError(shown, line, None, msg, "non_numeric"))
            continue
        if len(tokens) != layout.n_columns:
            parsed.errors.append(
                NgsimFormatError(
                    shown,
                    line,
                    None,
                    f"expected {layout.n_columns} columns, got {len(tokens)}: {_clip(text)!r}",
                    "column_count",
                )  # fmt: skip
            )
            continue
        if layout.location_col is not None:
            loc = tokens[layout.location_col].strip().strip('"')
            parsed.locations[loc] += 1
            if want is not None and _norm_location(loc) != want:
                continue
        values = []
        for name, col in zip(NGSIM_COLUMNS, layout.usecols, strict=True):
            token = tokens[col].strip().strip('"')
            if not _is_number(token):
                parsed.errors.append(
                    NgsimFormatError(shown, line, name, f"not a number: {token!r}", "non_numeric")
                )
                break
            values.append(float(token))
        else:
            rows.append(values)
            row_lines.append(line)
    if rows:
        parsed.add(np.array(rows, dtype=np.float64), np.array(row_lines, dtype=np.int64))


def _clip(text: str, n: int = 60) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def _check_values(
    values: np.ndarray, plausibility: Plausibility | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Row checks on (N, 18) float64 values in dtype order (ranges of `plausibility` if given).

    Returns (code (N,) int8: index into `_VALUE_REASONS`, 0 = fine; column (N,) int16 at fault).
    Each row gets the first failing check, in the order of `_VALUE_REASONS`.
    """
    if len(values) > _CHECK_ROWS:
        # By pieces: the checks' (n, 18) temporaries would otherwise add about the size of `values`.
        parts = [_check_values(values[lo : lo + _CHECK_ROWS], plausibility)
                 for lo in range(0, len(values), _CHECK_ROWS)]
        return np.concatenate([c for c, _ in parts]), np.concatenate([col for _, col in parts])
    n = len(values)
    code = np.zeros(n, dtype=np.int8)
    column = np.zeros(n, dtype=np.int16)

    def mark(bad: np.ndarray, cols: np.ndarray, c: int) -> None:
        rows = bad.any(axis=1) & (code == 0)
        if rows.any():
            code[rows] = c
            column[rows] = cols[bad[rows].argmax(axis=1)]

    with np.errstate(invalid="ignore"):
        mark(~np.isfinite(values), np.arange(_N_COLS), 1)
        ints = values[:, _INT_COLS]
        mark((ints != np.trunc(ints)) | (np.abs(ints) > _MAX_EXACT_INT), _INT_COLS, 2)
        mark(values[:, _SIZE_COLS] <= 0, _SIZE_COLS, 3)
        lane = values[:, [_LANE_COL]]
        mark((lane < LANE_IDS[0]) | (lane > LANE_IDS[1]), np.array([_LANE_COL]), 4)
        cls = values[:, [_CLASS_COL]]
        mark((cls < 1) | (cls > 3), np.array([_CLASS_COL]), 5)
        if plausibility is not None:
            p = plausibility
            pos = values[:, [_X_COL, _Y_COL]]
            lo = np.array([p.local_x_ft[0], p.local_y_ft[0]])
            hi = np.array([p.local_x_ft[1], p.local_y_ft[1]])
            mark((pos < lo) | (pos > hi), np.array([_X_COL, _Y_COL]), 6)
            vel = values[:, [_VEL_COL]]
            mark((vel < 0) | (vel > p.max_speed_ft_s), np.array([_VEL_COL]), 7)
            mark(np.abs(values[:, [_ACC_COL]]) > p.max_accel_ft_s2, np.array([_ACC_COL]), 8)
    return code, column


def _implied_faults(
    values: np.ndarray, order: np.ndarray, p: Plausibility
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Implausible steps between consecutive frames of a vehicle.

    order: indices of rows (valid, no duplicates) sorted by (vehicle_id, frame_id).  Returns
    (at, prev, code, column): for each step too fast (`_IMPLIED_SPEED`) or with too large a v_Vel
    change (`_IMPLIED_ACCEL`), the index of the later row, of the row before it, the code and the
    column at fault (Local_X / Local_Y, whichever moved more; v_Vel).
    """
    # Column views in file order when nothing was dropped or moved (the common case): no row copies.
    in_place = len(order) == len(values) and np.array_equal(order, np.arange(len(values)))

    def column_of(c: int) -> np.ndarray:
        return values[:, c] if in_place else values[order, c]

    vid, fr = column_of(0), column_of(1)
    step = (vid[1:] == vid[:-1]) & (fr[1:] == fr[:-1] + 1)
    x, y, vel = column_of(_X_COL), column_of(_Y_COL), column_of(_VEL_COL)
    dx, dy = np.diff(x), np.diff(y)
    fast = step & (dx * dx + dy * dy > (p.max_implied_speed_ft_s * FRAME_DT) ** 2)
    jerk = step & ~fast & (np.abs(np.diff(vel)) > p.max_implied_accel_ft_s2 * FRAME_DT)
    k = np.flatnonzero(fast | jerk)
    code = np.where(fast[k], _IMPLIED_SPEED, _IMPLIED_ACCEL).astype(np.int8)
    column = np.where(fast[k], np.where(np.abs(dx[k]) > np.abs(dy[k]), _X_COL, _Y_COL), _VEL_COL)
    return order[k + 1], order[k], code, column.astype(np.int16)


def _implied_message(code: int, values: np.ndarray, i: int, j: int, prev_line: int, p: Plausibility) -> str:
    """The message of an implausible step from row j (on prev_line) to row i."""
    vid = int(values[i, 0])
    if code == _IMPLIED_SPEED:
        d = float(np.hypot(values[i, _X_COL] - values[j, _X_COL], values[i, _Y_COL] - values[j, _Y_COL]))
        return (f"vehicle {vid} moves {d:.1f} ft in one frame from line {prev_line} "
                f"({d / FRAME_DT:.0f} ft/s, more than {p.max_implied_speed_ft_s:g})")
    v0, v1 = float(values[j, _VEL_COL]), float(values[i, _VEL_COL])
    return (f"vehicle {vid}: v_Vel goes from {v0:g} to {v1:g} ft/s in one frame after line {prev_line} "
            f"({abs(v1 - v0) / FRAME_DT:.0f} ft/s^2, more than {p.max_implied_accel_ft_s2:g})")


def _show(value: float, col: int) -> str:
    if NGSIM_DTYPE[col].kind == "i" and np.isfinite(value) and value == int(value):
        return str(int(value))
    return repr(float(value))


def _value_message(code: int, col: int, value: float, p: Plausibility | None = None) -> str:
    got = _show(value, col)
    if code == 1:
        return f"must be a finite number, got {got}"
    if code == 2:
        return f"must be an integer, got {got}"
    if code == 3:
        return f"must be positive, got {got}"
    if code == 4:
        return f"must be a lane id in {LANE_IDS[0]}..{LANE_IDS[1]}, got {got}"
    if code == 6:
        lo, hi = p.local_x_ft if col == _X_COL else p.local_y_ft
        return f"outside the study area: must be in [{lo:g}, {hi:g}] ft, got {got}"
    if code == 7:
        return f"implausible speed: must be in [0, {p.max_speed_ft_s:g}] ft/s, got {got}"
    if code == 8:
        return f"implausible acceleration: must be within +-{p.max_accel_ft_s2:g} ft/s^2, got {got}"
    codes = ", ".join(f"{k} ({name})" for k, name in VEHICLE_CLASSES.items())
    return f"must be a vehicle class, one of {codes}, got {got}"


@dataclass
class _Continuity:
    """Duplicates and gaps among valid rows, in (vehicle_id, frame_id) order."""

    order: np.ndarray  # indices of the valid rows to keep, sorted, duplicates removed
    dup_at: np.ndarray  # indices (into the valid rows) of second occurrences
    dup_first: np.ndarray  # for each, the index of the occurrence before it
    gap_at: np.ndarray  # indices of the first row after each gap
    gap_prev: np.ndarray  # for each, the index of the row before the gap


def _continuity(vid: np.ndarray, fr: np.ndarray) -> _Continuity:
    order = np.arange(len(vid)) if _is_sorted(vid, fr) else np.lexsort((fr, vid))
    sv, sf = vid[order], fr[order]
    dup = np.zeros(len(order), dtype=bool)
    dup[1:] = (sv[1:] == sv[:-1]) & (sf[1:] == sf[:-1])
    # The stable order keeps file order among equal keys: the flagged row is the later one.
    dup_pos = np.flatnonzero(dup)
    dup_at, dup_first = order[dup_pos], order[dup_pos - 1]
    order = order[~dup]
    sv, sf = vid[order], fr[order]
    gap_pos = np.flatnonzero((sv[1:] == sv[:-1]) & (sf[1:] != sf[:-1] + 1)) + 1
    return _Continuity(order, dup_at, dup_first, order[gap_pos], order[gap_pos - 1])


def _assemble(
    shown: str,
    values: np.ndarray,
    lines: np.ndarray,
    parsed: _Parsed,
    layout: _Layout,
    on_error: str,
    location: str | None,
    time_range: tuple[int, int] | None,
    plausibility: Plausibility | None,
) -> NgsimTable:
    """Validate the parsed values, then raise the first error or build the table."""
    code, column = _check_values(values, plausibility)

    def valid() -> tuple[bool, np.ndarray, _Continuity]:
        all_ok = not code.any()
        ok = np.arange(len(values)) if all_ok else np.flatnonzero(code == 0)
        vid = (values[:, 0] if all_ok else values[ok, 0]).astype(np.int64)
        fr = (values[:, 1] if all_ok else values[ok, 1]).astype(np.int64)
        return all_ok, ok, _continuity(vid, fr)

    all_ok, ok, cont = valid()
    prev_row = None
    if plausibility is not None and len(ok):
        at, prev, c_at, col_at = _implied_faults(values, ok[cont.order], plausibility)
        if len(at):
            # The later row of each implausible step becomes a bad row; gaps are then counted anew.
            code[at], column[at] = c_at, col_at
            prev_row = dict(zip(at.tolist(), prev.tolist(), strict=True))
            all_ok, ok, cont = valid()

    # Every fault as a lazily built error, keyed by its line, so that only the ones shown are built.
    def value_error(i: int) -> NgsimFormatError:
        c, col = int(code[i]), int(column[i])
        if c in (_IMPLIED_SPEED, _IMPLIED_ACCEL):
            j = prev_row[i]
            msg = _implied_message(c, values, i, j, int(lines[j]), plausibility)
        else:
            msg = _value_message(c, col, values[i, col], plausibility)
        return NgsimFormatError(shown, int(lines[i]), NGSIM_COLUMNS[col], msg, _VALUE_REASONS[c])

    def dup_error(j: int) -> NgsimFormatError:
        at, first = ok[cont.dup_at[j]], ok[cont.dup_first[j]]
        msg = (
            f"duplicate row for vehicle {int(values[at, 0])} at frame {int(values[at, 1])} "
            f"(already at line {int(lines[first])})"
        )
        if layout.location_col is not None and time_range is None:
            msg += "; this file may hold several recording periods: select one with time_range"
        elif np.any(values[at] != values[first]):
            msg += " with different values: are two recordings concatenated in this file?"
        return NgsimFormatError(shown, int(lines[at]), "Frame_ID", msg, "duplicate")

    def gap_error(j: int) -> NgsimFormatError:
        at, prev = ok[cont.gap_at[j]], ok[cont.gap_prev[j]]
        f0, f1 = int(values[prev, 1]), int(values[at, 1])
        msg = (
            f"vehicle {int(values[at, 0])} jumps from frame {f0} (line {int(lines[prev])}) to "
            f"{f1}, {f1 - f0 - 1} frames missing; on_error='skip' keeps the rows, to_tracks fills "
            f"a gap of up to {MAX_FILL_FRAMES} frames and makes separate vehicles of longer ones"
        )
        return NgsimFormatError(shown, int(lines[at]), "Frame_ID", msg, "frame_gap")

    # (first line, count, builder) per reason.
    found: dict[str, tuple[int, int, Callable[[], NgsimFormatError]]] = {}
    for err in parsed.errors:
        line, n, build = found.get(err.reason, (err.line, 0, lambda e=err: e))
        found[err.reason] = (line, n + 1, build)
    bad = np.flatnonzero(code)
    for c in np.unique(code[bad]):
        rows_c = bad[code[bad] == c]
        i = int(rows_c[np.argmin(lines[rows_c])])
        found[_VALUE_REASONS[c]] = (int(lines[i]), len(rows_c), lambda i=i: value_error(i))
    for reason, at, builder in (
        ("duplicate", cont.dup_at, dup_error),
        ("frame_gap", cont.gap_at, gap_error),
    ):
        if len(at):
            j = int(np.argmin(lines[ok[at]]))
            found[reason] = (int(lines[ok[at[j]]]), len(at), lambda j=j, b=builder: b(j))

    if on_error == "raise" and found:
        raise min(found.values(), key=lambda t: t[0])[2]()
    if len(cont.dup_at):
        # Two rows that claim the same vehicle and frame but disagree cannot both be true, and which
        # one is cannot be known: typically two recordings in one file.  Skipping one would replay a
        # silent mix of both, so the lenient reader refuses them as `check` does.  An exact repeat of
        # a row loses nothing and stays a counted, skipped row.
        at, first = ok[cont.dup_at], ok[cont.dup_first]
        conflict = np.flatnonzero(np.any(values[at] != values[first], axis=1))
        if len(conflict):
            raise dup_error(int(conflict[np.argmin(lines[at[conflict]])]))

    keep = ok[cont.order]
    if len(keep) == 0:
        raise _no_rows_error(shown, layout, parsed, found, location, time_range)
    reasons = {r: found[r][1] for r in SKIP_REASONS if r in found}
    # Messages first: the rows are compacted and turned into records in place below.
    examples = {r: str(found[r][2]()) for r in SKIP_REASONS if r in found}
    skipped = sum(n for r, n in reasons.items() if r != "frame_gap")
    notes = _consistency_notes(shown, values, lines, keep, bad)
    if len(keep) == len(values) and np.array_equal(keep, np.arange(len(values))):
        kept, kept_lines = np.ascontiguousarray(values), lines  # the common case: nothing moves
    elif np.all(np.diff(keep) > 0):
        # A sorted file that lost rows: move the kept rows down in place, by pieces (row i comes from
        # keep[i] >= i, never from a place already written), instead of a copy of every row.
        for lo in range(0, len(keep), _CHECK_ROWS):
            idx = keep[lo : lo + _CHECK_ROWS]
            values[lo : lo + len(idx)] = values[idx]
        kept, kept_lines = values[: len(keep)], lines[keep]
    else:
        kept, kept_lines = values[keep], lines[keep]
    rows = _values_to_rows(kept)
    for message in notes.values():
        warnings.warn(NgsimWarning(message), stacklevel=3)
    return NgsimTable(rows, shown, skipped, reasons, examples, kept_lines, notes)


def _consistency_notes(
    shown: str, values: np.ndarray, lines: np.ndarray, keep: np.ndarray, dropped: np.ndarray
) -> dict[str, str]:
    """Global_Time and Total_Frames checks on the kept rows `values[keep]` (see `WARNING_REASONS`).

    Global_Time: NGSIM's clock runs 100 ms per frame, so Global_Time - 100 * Frame_ID is one constant
    per file; rows off the file's most common constant are counted.  Total_Frames: each row must
    carry the number of rows of its Vehicle_ID in the file; a row dropped as bad (`dropped`, indices
    into `values`) still counts for its vehicle where its Vehicle_ID is readable, so that a skipped
    row is reported once, as skipped, and not again here.  Returns reason -> one-line message
    (file:line of the first offending row, the count); empty when all is consistent.
    """
    notes: dict[str, str] = {}
    if len(keep) == 0:
        return notes
    fr = values[keep, 1].astype(np.int64)
    offset = values[keep, _TIME_COL].astype(np.int64) - FRAME_MS * fr
    values_, counts = np.unique(offset, return_counts=True)
    clock = values_[np.argmax(counts)]
    off = np.flatnonzero(offset != clock)
    if len(off):
        i = off[np.argmin(lines[keep[off]])]
        j = keep[i]
        notes["global_time"] = (
            f"{shown}:{int(lines[j])}: field Global_Time: {len(off)} rows off the file's clock of "
            f"{FRAME_MS} ms per frame (Global_Time = {clock} + {FRAME_MS} * Frame_ID); first: vehicle "
            f"{int(values[j, 0])} frame {int(fr[i])} has {int(values[j, _TIME_COL])}, expected "
            f"{clock + FRAME_MS * int(fr[i])} (not used by the episode)"
        )
    vid = values[keep, 0].astype(np.int64)
    ids, inverse, n_rows = np.unique(vid, return_inverse=True, return_counts=True)
    gone = values[dropped, 0]
    with np.errstate(invalid="ignore"):
        gone = gone[np.isfinite(gone) & (gone == np.trunc(gone)) & (np.abs(gone) < _MAX_EXACT_INT)]
    gone_ids, gone_n = np.unique(gone.astype(np.int64), return_counts=True)
    where = np.searchsorted(ids, gone_ids)
    known = where < len(ids)
    known[known] = ids[where[known]] == gone_ids[known]
    n_rows = n_rows.copy()
    n_rows[where[known]] += gone_n[known]
    total = values[keep, _TOTAL_COL].astype(np.int64)
    wrong = total != n_rows[inverse.ravel()]
    if wrong.any():
        bad_rows = np.flatnonzero(wrong)
        i = bad_rows[np.argmin(lines[keep[bad_rows]])]
        j = keep[i]
        n_bad = len(np.unique(vid[bad_rows]))
        notes["total_frames"] = (
            f"{shown}:{int(lines[j])}: field Total_Frames: {n_bad} of {len(ids)} vehicles have a "
            f"Total_Frames that is not their number of rows; first: vehicle {int(vid[i])} has "
            f"Total_Frames {int(total[i])} and {int(n_rows[inverse.ravel()[i]])} rows (not used by the "
            "episode)"
        )
    return notes


def _values_to_rows(values: np.ndarray) -> np.ndarray:
    """(N, 18) C-contiguous float64 values (integrality checked) -> (N,) `NGSIM_DTYPE`, in place.

    Every field is 8 bytes with no padding, so a row of the structured array is the same 144 bytes
    as a row of the value matrix: writing the int64 bits into the integer columns and viewing the
    matrix as records avoids 18 strided field copies (0.5 s on a 1e6-row slot).
    """
    for lo in range(0, len(values), _CHECK_ROWS):  # by pieces, to keep the int copy small
        piece = values[lo : lo + _CHECK_ROWS]
        piece.view(np.int64)[:, _INT_COLS] = piece[:, _INT_COLS].astype(np.int64)
    return values.view(NGSIM_DTYPE).reshape(len(values))


assert NGSIM_DTYPE.itemsize == 8 * _N_COLS and all(
    NGSIM_DTYPE.fields[n][1] == 8 * i for i, n in enumerate(_FIELDS)
), "_values_to_rows relies on a packed layout of 8-byte fields"


def _no_rows_error(
    shown: str,
    layout: _Layout,
    parsed: _Parsed,
    found: dict,
    location: str | None,
    time_range: tuple[int, int] | None,
) -> NgsimFormatError:
    if parsed.n_data_lines == 0:
        return NgsimFormatError(shown, None, None, "no data rows after the header")
    if found:
        summary = ", ".join(f"{r}: {found[r][1]}" for r in SKIP_REASONS if r in found)
        first = min(found.values(), key=lambda t: t[0])[2]()
        return NgsimFormatError(shown, None, None, f"no valid rows ({summary}); first: {first}")
    if (
        layout.location_col is not None
        and location is not None
        and not any(_norm_location(k) == _norm_location(location) for k in parsed.locations)
    ):
        have = ", ".join(f"{k!r} ({n} rows)" for k, n in parsed.locations.most_common())
        return NgsimFormatError(
            shown, None, "Location", f"no rows for location {location!r}; the file has: {have}"
        )
    if time_range is not None:
        return NgsimFormatError(
            shown, None, "Global_Time", f"no rows with Global_Time in [{time_range[0]}, {time_range[1]})"
        )
    raise AssertionError("unreachable: rows were read, none rejected, yet none kept")


# --------------------------------------------------------------------------------------------------
# Writing

_WS_FORMAT = " ".join("%d" if NGSIM_DTYPE[n].kind == "i" else "%.3f" for n in _FIELDS) + "\n"
_CSV_FORMAT = _WS_FORMAT.replace(" ", ",")
_WRITE_ROWS_PER_CHUNK = 100_000


def write_ngsim(
    path: str | os.PathLike,
    rows_or_table: NgsimTable | np.ndarray,
    *,
    allow_gaps: bool = False,
    plausibility: Plausibility | None = I80_PLAUSIBILITY,
) -> Path:
    """Write rows in the whitespace NGSIM format, atomically; returns the path.

    rows_or_table: an `NgsimTable` or a structured array with the fields of `NGSIM_DTYPE` (any
    order and numeric types; written in the given row order).  Floats get 3 decimals, integers are
    written as integers; a ".gz" path is gzipped (deterministically).  Rows the reader would reject
    raise `NgsimFormatError` (line = the line the row would have had) and nothing is written;
    frame gaps only with allow_gaps=True (such a file then reads with on_error="skip").  plausibility:
    as in `read_ngsim` (write with the ranges the file will be read with).
    """
    rows = _rows_for_writing(path, rows_or_table, allow_gaps, 1, plausibility)
    return _atomic_write(path, lambda f: _write_rows(f, rows, _WS_FORMAT))


def write_ngsim_csv(
    path: str | os.PathLike,
    rows_or_table: NgsimTable | np.ndarray,
    *,
    location: str | None = None,
    allow_gaps: bool = False,
    plausibility: Plausibility | None = I80_PLAUSIBILITY,
) -> Path:
    """Write rows as CSV with a header of `NGSIM_COLUMNS` (plus a Location column if given).

    Same validation, rounding and atomicity as `write_ngsim`; `read_ngsim` reads it back.
    """
    rows = _rows_for_writing(path, rows_or_table, allow_gaps, 2, plausibility)
    columns = list(NGSIM_COLUMNS) + ([] if location is None else ["Location"])
    if location is not None and ("," in location or '"' in location or "\n" in location):
        raise ValueError(f"location must not contain commas, quotes or newlines: {location!r}")
    fmt = _CSV_FORMAT
    if location is not None:
        fmt = fmt[:-1] + "," + location.replace("%", "%%") + "\n"

    def write(f: IO[str]) -> None:
        f.write(",".join(columns) + "\n")
        _write_rows(f, rows, fmt)

    return _atomic_write(path, write)


def _rows_for_writing(
    path: str | os.PathLike,
    rows_or_table: NgsimTable | np.ndarray,
    allow_gaps: bool,
    first_line: int,
    plausibility: Plausibility | None,
) -> np.ndarray:
    rows = rows_or_table.rows if isinstance(rows_or_table, NgsimTable) else _coerce_rows(rows_or_table)
    shown = os.fspath(path)
    if len(rows) == 0:
        # The reader rejects an empty file; writing one would only move the error.
        raise NgsimFormatError(shown, None, None, "refusing to write: no rows")
    values = np.column_stack([rows[n].astype(np.float64) for n in _FIELDS])
    code, column = _check_values(values, plausibility)
    bad = np.flatnonzero(code)
    if len(bad):
        i, col = int(bad[0]), int(column[bad[0]])
        msg = _value_message(int(code[i]), col, values[i, col], plausibility)
        raise NgsimFormatError(
            shown, i + first_line, NGSIM_COLUMNS[col], f"refusing to write: {msg}",
            _VALUE_REASONS[code[i]],
        )  # fmt: skip
    cont = _continuity(rows["vehicle_id"], rows["frame_id"])
    if plausibility is not None:
        at, prev, c_at, col_at = _implied_faults(values, cont.order, plausibility)
        if len(at):
            j = int(np.argmin(at))
            i, c = int(at[j]), int(c_at[j])
            msg = _implied_message(c, values, i, int(prev[j]), int(prev[j]) + first_line, plausibility)
            raise NgsimFormatError(shown, i + first_line, NGSIM_COLUMNS[int(col_at[j])],
                                   f"refusing to write: {msg}", _VALUE_REASONS[c])
    for at, prev, reason, what in (
        (cont.dup_at, cont.dup_first, "duplicate", "duplicate (vehicle_id, frame_id) of row"),
        (cont.gap_at, cont.gap_prev, "frame_gap", "frame gap (pass allow_gaps=True) after row"),
    ):
        if len(at) and (reason == "duplicate" or not allow_gaps):
            j = int(np.argmin(at))
            raise NgsimFormatError(
                shown, int(at[j]) + first_line, "Frame_ID",
                f"refusing to write: {what} on line {int(prev[j]) + first_line}", reason,
            )  # fmt: skip
    return rows


def _write_rows(f: IO[str], rows: np.ndarray, fmt: str) -> None:
    for lo in range(0, len(rows), _WRITE_ROWS_PER_CHUNK):
        chunk = rows[lo : lo + _WRITE_ROWS_PER_CHUNK].tolist()
        f.write("".join([fmt % r for r in chunk]))


def _atomic_write(path: str | os.PathLike, write: Callable[[IO[str]], None]) -> Path:
    """Write through `write` to a temp file beside `path`, fsync, then rename over `path`.

    Readers see either the old file or the complete new one, never a half-written one.
    """
    path = Path(path)
    if path.exists():
        mode = stat.S_IMODE(path.stat().st_mode)
    else:
        umask = os.umask(0)  # the only portable way to read the umask is to set it
        os.umask(umask)
        mode = 0o666 & ~umask  # what a plain open() would have given
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as raw:
            if path.suffix == ".gz":
                # filename="" and mtime=0 keep the temp name and the clock out of the gzip header.
                gz = gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0)
                with io.TextIOWrapper(gz, encoding="ascii", newline="\n") as text:
                    write(text)  # closing the wrapper closes gz, which writes the trailer
            else:
                text = io.TextIOWrapper(raw, encoding="ascii", newline="\n")
                write(text)
                text.flush()
                text.detach()  # leave raw open for the fsync
            raw.flush()
            os.fsync(raw.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


# --------------------------------------------------------------------------------------------------
# Tracks in SI units, world frame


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


# --------------------------------------------------------------------------------------------------


def slot_name(path: str | os.PathLike) -> str | None:
    """The time slot in an NGSIM file name: "trajectories-0500-0515.txt" -> "0500-0515", else None."""
    match = re.search(r"(?<!\d)(\d{4})-(\d{4})(?!\d)", os.path.basename(os.fspath(path)))
    return None if match is None else f"{match.group(1)}-{match.group(2)}"
