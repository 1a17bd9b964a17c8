"""The NGSIM format itself: columns, units, accepted values and the errors and warnings of a bad file.

Everything here is file units (feet, ft/s, ms) except `FOOT` and `FRAME_DT`, the conversions to SI.
The package docstring (`cosim.ngsim`) describes the format; the other modules read (`reader`),
write (`writer`) and convert (`tracks`) it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import numpy as np

from cosim.errors import InputError
from ppuu.units import DT, FOOT  # noqa: F401  (FOOT re-exported: the package's name for it)

FRAME_DT = DT
"""Seconds per NGSIM frame (10 Hz): `ppuu.units.DT`, the model's step, which is this frame."""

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


def slot_name(path: str | os.PathLike) -> str | None:
    """The time slot in an NGSIM file name: "trajectories-0500-0515.txt" -> "0500-0515", else None."""
    match = re.search(r"(?<!\d)(\d{4})-(\d{4})(?!\d)", os.path.basename(os.fspath(path)))
    return None if match is None else f"{match.group(1)}-{match.group(2)}"
