"""Writing NGSIM files: the whitespace format (`write_ngsim`) and the CSV variant (`write_ngsim_csv`),
validated as the reader would, atomically, floats with NGSIM's 3 decimals.
"""

from __future__ import annotations

import gzip
import io
import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

import numpy as np

from cosim.ngsim.schema import (
    _FIELDS,
    I80_PLAUSIBILITY,
    NGSIM_COLUMNS,
    NGSIM_DTYPE,
    NgsimFormatError,
    Plausibility,
)
from cosim.ngsim.table import NgsimTable, _coerce_rows
from cosim.ngsim.validate import (
    _VALUE_REASONS,
    _check_values,
    _continuity,
    _implied_faults,
    _implied_message,
    _value_message,
)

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
