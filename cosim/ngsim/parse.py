"""Tokenising an NGSIM file: its bytes (gzip, byte-order mark, binary and archive refusal), the layout
of its lines (whitespace or CSV, header or not, Location column) and blocks of lines parsed into one
float64 array, fast with numpy's C `loadtxt`, line by line where a block does not parse.  Nothing here
judges values: that is `cosim.ngsim.validate`, called by `cosim.ngsim.reader`.
"""

from __future__ import annotations

import csv
import gzip
import io
import os
import re
import warnings
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from cosim.ngsim.schema import _N_COLS, NGSIM_COLUMNS, NgsimFormatError

_BLOCK_BYTES = 4 << 20  # ~40k lines: big enough for loadtxt's speed, small for a slow re-read
# Bytes that never occur in a text file (control characters other than tab, newlines, form feed); only
# the first 64 KB are scanned (enough for any binary format), later junk lines are ordinary bad rows.
_BINARY = re.compile(rb"[\x00-\x08\x0e-\x1f\x7f]")
_ARCHIVES = {b"PK\x03\x04": "zip", b"BZh": "bzip2", b"\xfd7zXZ\x00": "xz", b"\x28\xb5\x2f\xfd": "zstd",
             b"7z\xbc\xaf": "7z"}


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
