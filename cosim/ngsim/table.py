"""`NgsimTable`: the validated rows of one NGSIM file, in file units, sorted by (vehicle_id, frame_id)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from cosim.ngsim.schema import _FIELDS, NGSIM_DTYPE, slot_name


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
