"""`read_ngsim`: check the memory, parse (`cosim.ngsim.parse`), validate (`cosim.ngsim.validate`), then
raise the first fault or build the `NgsimTable`, skipping and counting bad rows, warning about
Global_Time and Total_Frames.
"""

from __future__ import annotations

import os
import resource
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

from cosim.ngsim.parse import (
    _blocks,
    _detect_layout,
    _Layout,
    _norm_location,
    _parse_block_fast,
    _parse_block_slow,
    _Parsed,
    _read_bytes,
)
from cosim.ngsim.schema import (
    _FIELDS,
    _INT_COLS,
    _N_COLS,
    _TIME_COL,
    _TOTAL_COL,
    FRAME_MS,
    I80_PLAUSIBILITY,
    MAX_FILL_FRAMES,
    NGSIM_COLUMNS,
    NGSIM_DTYPE,
    SKIP_REASONS,
    NgsimFormatError,
    NgsimWarning,
    Plausibility,
)
from cosim.ngsim.table import NgsimTable
from cosim.ngsim.validate import (
    _CHECK_ROWS,
    _IMPLIED_ACCEL,
    _IMPLIED_SPEED,
    _MAX_EXACT_INT,
    _VALUE_REASONS,
    _check_values,
    _Continuity,
    _continuity,
    _implied_faults,
    _implied_message,
    _value_message,
)

MEMORY_FACTOR = 3.0
"""Peak memory of `read_ngsim` per byte of text: measured 2.4 on a 120 MB, 1e6-row whitespace file (the
text and the (N, 18) float64 rows, 1.2x, while parsing; validation works in pieces) and 2.8 on the same
text gzipped (the compressed bytes too), rounded up.  `check_memory` refuses files whose need exceeds
what is available."""
MEMORY_OVERHEAD = 32 << 20
"""[bytes] Memory of a read beyond `MEMORY_FACTOR` times the text: the parser's per-block buffers
(measured ~21 MB on a 20 MB file, where the peak is 3.2 times the text)."""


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
