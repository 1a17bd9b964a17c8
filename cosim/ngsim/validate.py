"""Row checks shared by the reader and the writers: values (finite, integer, positive sizes, Lane_ID,
v_Class, the `Plausibility` ranges), implausible steps between consecutive frames, and duplicates and
gaps (`_continuity`), with the one-line message of each fault.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cosim.ngsim.schema import (
    _ACC_COL,
    _CLASS_COL,
    _INT_COLS,
    _LANE_COL,
    _N_COLS,
    _SIZE_COLS,
    _VEL_COL,
    _X_COL,
    _Y_COL,
    FRAME_DT,
    LANE_IDS,
    NGSIM_DTYPE,
    VEHICLE_CLASSES,
    Plausibility,
)
from cosim.ngsim.table import _is_sorted

_MAX_EXACT_INT = 2.0**53  # integers beyond this do not survive a float64 parse
_CHECK_ROWS = 1 << 16  # rows per piece of the vectorised checks (bounds their temporaries)
# Row-check codes (index into this tuple); 0 means the row is fine.
_VALUE_REASONS = ("", "non_finite", "non_integer", "non_positive_size", "lane_id", "v_class", "out_of_area",
                  "speed", "acceleration", "implied_speed", "implied_accel")
_IMPLIED_SPEED, _IMPLIED_ACCEL = _VALUE_REASONS.index("implied_speed"), _VALUE_REASONS.index("implied_accel")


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
