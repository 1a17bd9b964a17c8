"""Tests of the NGSIM reader, writer and SI tracks (the cosim/ngsim/ package).

Fixtures are generated in tmp_path: `_lines` builds NGSIM text rows (padded like the real files) for a
few vehicles driving along lane 2, and each bad-row test breaks one of them.
"""

from __future__ import annotations

import gzip
import os
import pickle
import time

import numpy as np
import pytest

from cosim import ngsim
from cosim.ngsim import (
    FOOT,
    FRAME_DT,
    NGSIM_COLUMNS,
    NGSIM_DTYPE,
    NgsimFormatError,
    NgsimTable,
    read_ngsim,
    slot_name,
    to_tracks,
    write_ngsim,
    write_ngsim_csv,
)

T0 = 1113433135300  # Global_Time of frame 0 [ms], as in I-80 0400-0415

# `_row` writes Total_Frames 10 whatever the file holds, which the reader rightly warns about; those
# warnings-only checks are tested in test_ngsim_hostile.py.
pytestmark = pytest.mark.filterwarnings("ignore::cosim.ngsim.NgsimWarning")


def _row(vid: int, frame: int, **over: object) -> list[str]:
    """One NGSIM row as 18 strings: vehicle `vid` in lane 2 at 30 ft/s, 15 ft x 6 ft."""
    values = {
        "Vehicle_ID": vid,
        "Frame_ID": frame,
        "Total_Frames": 10,
        "Global_Time": T0 + 100 * frame,
        "Local_X": f"{6.0 + 12 * (vid % 3):.3f}",
        "Local_Y": f"{100.0 + 3.0 * frame + 40 * vid:.3f}",
        "Global_X": f"{6042842.116 + frame:.3f}",
        "Global_Y": f"{2133117.662 + 2 * frame:.3f}",
        "v_Length": "15.0",
        "v_Width": "6.0",
        "v_Class": 2,
        "v_Vel": "30.00",
        "v_Acc": "0.00",
        "Lane_ID": 2,
        "Preceding": 0,
        "Following": 0,
        "Space_Headway": "0.00",
        "Time_Headway": "9999.99",
    }
    values.update(over)
    return [str(values[c]) for c in NGSIM_COLUMNS]


def _lines(n_vehicles: int = 3, n_frames: int = 10, first_frame: int = 20) -> list[list[str]]:
    return [_row(v, f) for v in range(1, n_vehicles + 1) for f in range(first_frame, first_frame + n_frames)]


def _write_text(path, lines: list[list[str]], header: str | None = None, sep: str = "  ") -> str:
    text = "".join(sep.join(tokens) + "\n" for tokens in lines)
    if header is not None:
        text = header + "\n" + text
    path.write_text(text)
    return str(path)


def _rows(n_vehicles: int = 4, n_frames: int = 30) -> np.ndarray:
    """Structured rows with non-trivial decimals in every float field."""
    n = n_vehicles * n_frames
    rows = np.zeros(n, dtype=NGSIM_DTYPE)
    vid = np.repeat(np.arange(1, n_vehicles + 1), n_frames)
    fr = np.tile(np.arange(n_frames), n_vehicles) + 5
    rng = np.random.default_rng(0)
    rows["vehicle_id"], rows["frame_id"], rows["total_frames"] = vid, fr, n_frames
    rows["global_time"] = T0 + 100 * fr
    for name in ("global_x", "global_y", "space_headway"):
        rows[name] = np.round(rng.uniform(-50, 2000, n), 3)
    # Positions, speeds and accelerations vary but stay plausible (ngsim.Plausibility).
    rows["local_x"] = np.round(6.0 + 12 * (vid % 3) + rng.uniform(-0.5, 0.5, n), 3)
    rows["local_y"] = np.round(100.0 + 40 * vid + 3.0 * fr + rng.uniform(0, 0.9, n), 3)
    rows["v_vel"] = np.round(30.0 + rng.uniform(-2, 2, n), 3)
    rows["v_acc"] = np.round(rng.uniform(-11, 11, n), 3)
    rows["v_length"], rows["v_width"] = 14.5, 6.123
    rows["v_class"] = (vid % 3) + 1
    rows["lane_id"] = (fr % 8) + 1
    rows["preceding"], rows["following"] = vid + 1, vid - 1
    rows["time_headway"] = 9999.99
    return rows


def _assert_rows_equal(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype == NGSIM_DTYPE
    for name in NGSIM_DTYPE.names:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


# --------------------------------------------------------------------------------------------------
# Reading good files, round trips


def test_reads_whitespace_file_into_sorted_typed_rows(tmp_path):
    path = _write_text(tmp_path / "trajectories-0400-0415.txt", _lines())
    table = read_ngsim(path)
    assert table.rows.dtype == NGSIM_DTYPE
    assert table.n_rows == 30 and table.n_vehicles == 3 and table.n_frames == 10
    assert table.frame_range == (20, 29) and table.lanes == (2,)
    assert table.slot == "0400-0415" and table.skipped == 0 and table.skipped_reasons == {}
    first = table.rows[0]
    assert first["vehicle_id"] == 1 and first["frame_id"] == 20
    assert first["global_time"] == T0 + 2000  # int64, exact
    assert first["local_y"] == 100.0 + 60 + 40 and first["time_headway"] == 9999.99
    np.testing.assert_array_equal(table.lines[:3], [1, 2, 3])
    assert len(table.vehicle(2)) == 10 and len(table.vehicle(99)) == 0
    assert "30 rows" in repr(table) and "3 vehicles" in repr(table)


def test_unsorted_file_is_sorted_and_keeps_line_numbers(tmp_path):
    lines = _lines(2, 3)
    path = _write_text(tmp_path / "t.txt", lines[::-1])  # vehicle 2 first, frames descending
    table = read_ngsim(path)
    assert table.rows["vehicle_id"].tolist() == [1, 1, 1, 2, 2, 2]
    assert table.rows["frame_id"].tolist() == [20, 21, 22] * 2
    assert table.lines.tolist() == [6, 5, 4, 3, 2, 1]


def test_write_then_read_round_trips_every_field_exactly(tmp_path):
    rows = _rows()
    path = write_ngsim(tmp_path / "out.txt", rows)
    _assert_rows_equal(read_ngsim(path).rows, rows)


def test_read_write_read_equals_read_on_ngsim_style_text(tmp_path):
    lines = _lines(4, 12)
    lines[5] = _row(1, 25, Lane_ID=7, v_Class=3, Preceding=2, Following=3, Space_Headway="55.63")
    lines[6] = _row(1, 26, Lane_ID=8, Local_X="-0.217", v_Acc="-11.25", Time_Headway="1.87")
    src = _write_text(tmp_path / "src.txt", lines, sep="   ")
    first = read_ngsim(src)
    second = read_ngsim(write_ngsim(tmp_path / "copy.txt", first))
    _assert_rows_equal(first.rows, second.rows)
    # NGSIM's layout: integers as integers, floats with 3 decimals.
    line = (tmp_path / "copy.txt").read_text().splitlines()[0].split()
    assert line[0] == "1" and line[3] == str(T0 + 2000) and line[4] == "18.000"


def test_csv_writer_round_trips(tmp_path):
    rows = _rows(3, 5)
    path = write_ngsim_csv(tmp_path / "out.csv", rows, location="i-80")
    header = (tmp_path / "out.csv").read_text().splitlines()[0]
    assert header.startswith("Vehicle_ID,Frame_ID,") and header.endswith(",Location")
    _assert_rows_equal(read_ngsim(path).rows, rows)


def test_gzipped_files_read_and_write(tmp_path):
    rows = _rows(2, 4)
    path = write_ngsim(tmp_path / "t.txt.gz", rows)
    with open(path, "rb") as f:
        assert f.read(2) == b"\x1f\x8b"
    _assert_rows_equal(read_ngsim(path).rows, rows)
    # Deterministic: same rows, same bytes.
    again = write_ngsim(tmp_path / "u.txt.gz", rows)
    assert open(path, "rb").read() == open(again, "rb").read()


def test_writer_is_atomic_and_refuses_rows_the_reader_rejects(tmp_path, monkeypatch):
    target = tmp_path / "t.txt"
    write_ngsim(target, _rows(2, 3))
    before = target.read_bytes()
    bad = _rows(2, 3)
    bad["v_width"][4] = 0.0
    with pytest.raises(NgsimFormatError) as err:
        write_ngsim(target, bad)
    assert err.value.line == 5 and err.value.field == "v_Width"
    assert "refusing to write" in str(err.value)
    gappy = _rows(2, 3)[[0, 2, 3, 4, 5]]
    with pytest.raises(NgsimFormatError, match="frame gap"):
        write_ngsim(target, gappy)

    # A crash at the last moment leaves the old file and no temp file behind.
    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(ngsim.writer.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_ngsim(target, _rows(3, 3))
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert os.listdir(tmp_path) == ["t.txt"]
    with pytest.raises(NgsimFormatError, match="no rows"):
        write_ngsim(target, _rows(2, 3)[:0])
    # With allow_gaps the gappy rows are written; they read back with on_error="skip".
    write_ngsim(target, gappy, allow_gaps=True)
    assert read_ngsim(target, on_error="skip").skipped_reasons == {"frame_gap": 1}


def test_table_coerces_structured_arrays_by_field_name():
    rows = _rows(2, 3)
    other = np.zeros(
        len(rows), dtype=[(n, np.float32 if n == "v_acc" else np.float64) for n in rows.dtype.names[::-1]]
    )
    for n in rows.dtype.names:
        other[n] = rows[n]
    table = NgsimTable(other[::-1])
    assert table.rows.dtype == NGSIM_DTYPE
    np.testing.assert_array_equal(table.rows["frame_id"], rows["frame_id"])
    other["vehicle_id"][0] = 1.5
    with pytest.raises(ValueError, match="vehicle_id"):
        NgsimTable(other)


# --------------------------------------------------------------------------------------------------
# Bad rows: each kind reports its line and field, and on_error="skip" counts it


def _set(lines, i, column, value):
    lines[i][NGSIM_COLUMNS.index(column)] = value


BAD_ROWS = {
    # name: (mutation of the 30 fixture lines (vehicles 1-3, frames 20-29), line reported, field,
    #        reason, rows kept when skipping, whether the dropped row leaves a gap in its vehicle)
    "column_count": (lambda ls: ls[6].pop(), 7, None, "column_count", 29, True),
    "non_numeric": (lambda ls: _set(ls, 11, "Local_Y", "12,5"), 12, "Local_Y", "non_numeric", 29, True),
    "nan": (lambda ls: _set(ls, 3, "Local_X", "nan"), 4, "Local_X", "non_finite", 29, True),
    "inf": (lambda ls: _set(ls, 19, "v_Vel", "inf"), 20, "v_Vel", "non_finite", 29, False),
    "non_integer": (lambda ls: _set(ls, 8, "Preceding", "12.5"), 9, "Preceding", "non_integer", 29, True),
    "length": (lambda ls: _set(ls, 14, "v_Length", "-3.0"), 15, "v_Length", "non_positive_size", 29, True),
    "width": (lambda ls: _set(ls, 2, "v_Width", "0"), 3, "v_Width", "non_positive_size", 29, True),
    "lane_high": (lambda ls: _set(ls, 21, "Lane_ID", "9"), 22, "Lane_ID", "lane_id", 29, True),
    "lane_zero": (lambda ls: _set(ls, 0, "Lane_ID", "0"), 1, "Lane_ID", "lane_id", 29, False),
    "v_class": (lambda ls: _set(ls, 25, "v_Class", "4"), 26, "v_Class", "v_class", 29, True),
    # Line 8 repeated after line 16: the second occurrence (line 17) is reported and dropped.
    "duplicate": (lambda ls: ls.insert(16, list(ls[7])), 17, "Frame_ID", "duplicate", 30, False),
    # Vehicle 2 loses frames 24-25 (lines 15-16): the first row after the gap is reported, the
    # rows are kept.
    "frame_gap": (lambda ls: ls.__delitem__(slice(14, 16)), 15, "Frame_ID", "frame_gap", 28, False),
    # Plausibility (issue 11 item 3): positions in the study area, speeds, accelerations.
    "local_y_1e30": (lambda ls: _set(ls, 12, "Local_Y", "1e30"), 13, "Local_Y", "out_of_area", 29, True),
    "local_x_far": (lambda ls: _set(ls, 4, "Local_X", "500.0"), 5, "Local_X", "out_of_area", 29, True),
    "negative_speed": (lambda ls: _set(ls, 16, "v_Vel", "-5.00"), 17, "v_Vel", "speed", 29, True),
    "speed_high": (lambda ls: _set(ls, 17, "v_Vel", "900.00"), 18, "v_Vel", "speed", 29, True),
    "acceleration": (lambda ls: _set(ls, 23, "v_Acc", "-400.0"), 24, "v_Acc", "acceleration", 29, True),
    # The last row of vehicle 1 (line 10) jumps 50 ft ahead: a 530 ft/s step.
    "jump": (lambda ls: _set(ls, 9, "Local_Y", f"{float(ls[9][5]) + 50:.3f}"), 10, "Local_Y",
             "implied_speed", 29, False),
    # The last row of vehicle 3 (line 30): v_Vel 30 -> 45 ft/s in 0.1 s, 150 ft/s^2.
    "speed_step": (lambda ls: _set(ls, 29, "v_Vel", "45.00"), 30, "v_Vel", "implied_accel", 29, False),
}


@pytest.mark.parametrize("block_bytes", [4 << 20, 300], ids=["one_block", "many_blocks"])
@pytest.mark.parametrize("kind", list(BAD_ROWS))
def test_bad_row_is_reported_with_line_and_field_and_counted_when_skipping(
    tmp_path, monkeypatch, kind, block_bytes
):
    monkeypatch.setattr(ngsim.parse, "_BLOCK_BYTES", block_bytes)  # errors in later blocks, too
    mutate, line, field, reason, kept, leaves_gap = BAD_ROWS[kind]
    lines = _lines()
    mutate(lines)
    path = _write_text(tmp_path / "trajectories-0500-0515.txt", lines)

    with pytest.raises(NgsimFormatError) as info:
        read_ngsim(path)
    err = info.value
    assert (err.line, err.field, err.reason) == (line, field, reason)
    prefix = f"{path}:{line}: " + (f"field {field}: " if field else "")
    assert str(err).startswith(prefix)

    table = read_ngsim(path, on_error="skip")
    expected = {reason: 1} | ({"frame_gap": 1} if leaves_gap else {})
    assert table.skipped_reasons == expected
    assert table.skipped == (0 if reason == "frame_gap" else 1)
    assert table.n_rows == kept
    assert table.skipped_examples[reason] == str(err)
    # The rows kept are exactly the good ones.
    assert not np.any(table.rows["lane_id"] > 8) and np.all(table.rows["v_length"] > 0)


def test_a_spike_reports_its_own_line_and_plausibility_can_be_turned_off(tmp_path):
    lines = _lines()
    _set(lines, 4, "Local_Y", "600.000")  # vehicle 1, frame 24: 390 ft ahead of its neighbours
    path = _write_text(tmp_path / "t.txt", lines)
    with pytest.raises(NgsimFormatError) as info:
        read_ngsim(path)
    assert (info.value.line, info.value.field, info.value.reason) == (5, "Local_Y", "implied_speed")
    assert "from line 4" in str(info.value) and "ft/s, more than 200" in str(info.value)
    # Skipping drops the spike and the row after it (the step back is as implausible).
    table = read_ngsim(path, on_error="skip")
    assert table.skipped_reasons == {"implied_speed": 2, "frame_gap": 1} and table.n_rows == 28
    assert read_ngsim(path, plausibility=None).n_rows == 30
    wide = ngsim.Plausibility(max_implied_speed_ft_s=5000.0)
    assert read_ngsim(path, plausibility=wide).n_rows == 30


def test_writer_refuses_implausible_rows_unless_told_otherwise(tmp_path):
    rows = _rows(2, 4)
    rows["local_y"][5] = 1e30
    with pytest.raises(NgsimFormatError, match=r":6: field Local_Y: refusing to write: outside the study"):
        write_ngsim(tmp_path / "t.txt", rows)
    rows["local_y"][5] = rows["local_y"][4] + 100.0
    with pytest.raises(NgsimFormatError, match=r":6: field Local_Y: refusing to write: vehicle 2 moves"):
        write_ngsim(tmp_path / "t.txt", rows)
    write_ngsim(tmp_path / "t.txt", rows, plausibility=None)
    assert read_ngsim(tmp_path / "t.txt", plausibility=None).n_rows == 8


def test_format_errors_are_input_errors():
    from cosim.errors import InputError

    assert issubclass(NgsimFormatError, InputError)


BINARY_FILES = {
    # name: (file name, bytes, part of the one-line message)
    "random_bytes": ("t.txt", np.random.default_rng(3).bytes(5000), "binary data"),
    "short_random": ("t.txt", bytes(range(0, 256, 7)), "binary data"),
    "truncated_gz": ("t.txt.gz", (lambda z: z[: len(z) // 2])(gzip.compress(
        "".join("  ".join(t) + "\n" for t in _lines(20, 50)).encode())), "corrupt or truncated gzip"),
    "not_gzip_after_magic": ("t.txt.gz", b"\x1f\x8b" + b"garbage" * 10, "corrupt or truncated gzip"),
    "zip": ("t.zip", b"PK\x03\x04" + b"\x14" * 40, "a zip archive"),
    "bzip2": ("t.txt.bz2", b"BZh91AY&SY" + bytes(40), "a bzip2 archive"),
}


@pytest.mark.parametrize("kind", list(BINARY_FILES))
def test_binary_or_compressed_input_is_one_error_naming_the_file(tmp_path, kind):
    # Issue 11 item 4: random bytes gave `_csv.Error`, a truncated .gz an `EOFError`.
    name, data, message = BINARY_FILES[kind]
    path = tmp_path / name
    path.write_bytes(data)
    for mode in ("raise", "skip"):
        with pytest.raises(NgsimFormatError, match=message) as info:
            read_ngsim(path, on_error=mode)
        assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)


def test_a_stray_carriage_return_in_a_csv_line_is_a_bad_row(tmp_path):
    lines = _lines(2, 3)
    body = [",".join(NGSIM_COLUMNS)] + [",".join(t) for t in lines]
    body[3] = body[3].replace(",", ",\r", 1)  # inside line 4
    (tmp_path / "t.csv").write_bytes(("\n".join(body) + "\n").encode())
    with pytest.raises(NgsimFormatError, match="unreadable line") as info:
        read_ngsim(tmp_path / "t.csv")
    assert info.value.line == 4
    assert read_ngsim(tmp_path / "t.csv", on_error="skip").n_rows == 5


def test_message_reads_like_a_compiler_error(tmp_path):
    lines = _lines()
    _set(lines, 23, "v_Length", "-3.0")
    path = _write_text(tmp_path / "trajectories-0500-0515.txt", lines)
    with pytest.raises(NgsimFormatError) as info:
        read_ngsim(path)
    assert str(info.value) == f"{path}:24: field v_Length: must be positive, got -3.0"


def test_first_offending_line_wins_and_skip_counts_all(tmp_path, monkeypatch):
    monkeypatch.setattr(ngsim.parse, "_BLOCK_BYTES", 500)
    lines = _lines(5, 10)
    _set(lines, 40, "Lane_ID", "12")
    _set(lines, 30, "Local_Y", "x")  # tokenisation error, in an earlier line than the lane error
    _set(lines, 35, "v_Class", "0")
    _set(lines, 36, "v_Class", "7")
    path = _write_text(tmp_path / "t.txt", lines)
    with pytest.raises(NgsimFormatError) as info:
        read_ngsim(path)
    assert (info.value.line, info.value.field) == (31, "Local_Y")
    table = read_ngsim(path, on_error="skip")
    assert table.skipped == 4
    # Vehicle 4 loses frames 25-26 in the middle: one gap; the other drops are first rows.
    assert table.skipped_reasons == {"non_numeric": 1, "lane_id": 1, "v_class": 2, "frame_gap": 1}
    assert ":36: field v_Class" in table.skipped_examples["v_class"]


def test_empty_and_all_bad_files_raise_in_both_modes(tmp_path):
    empty = tmp_path / "empty.txt"
    empty.write_text("\n  \n")
    for mode in ("raise", "skip"):
        with pytest.raises(NgsimFormatError, match="file is empty"):
            read_ngsim(empty, on_error=mode)
    lines = _lines(1, 2)
    for tokens in lines:
        tokens[NGSIM_COLUMNS.index("v_Class")] = "5"
    bad = _write_text(tmp_path / "bad.txt", lines)
    with pytest.raises(NgsimFormatError, match=r"no valid rows \(v_class: 2\)"):
        read_ngsim(bad, on_error="skip")


def test_blank_lines_and_crlf_keep_line_numbers(tmp_path):
    lines = _lines(1, 4)
    _set(lines, 3, "v_Length", "-1.5")
    text = (
        "\r\n".join("  ".join(t) for t in lines[:2])
        + "\r\n\r\n"
        + "\r\n".join("  ".join(t) for t in lines[2:])
    )
    (tmp_path / "t.txt").write_bytes(text.encode())
    with pytest.raises(NgsimFormatError) as info:
        read_ngsim(tmp_path / "t.txt")
    assert info.value.line == 5  # lines 1-2 data, 3 blank, 4-5 data


def test_error_survives_pickling_for_worker_processes():
    err = NgsimFormatError("f.txt", 3, "Lane_ID", "must be a lane id in 1..8, got 9", "lane_id")
    again = pickle.loads(pickle.dumps(err))
    assert str(again) == str(err) == "f.txt:3: field Lane_ID: must be a lane id in 1..8, got 9"
    assert again.reason == "lane_id"


# --------------------------------------------------------------------------------------------------
# The CSV variant


CSV_HEADER = (
    "Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,v_length,"
    "v_Width,v_Class,v_Vel,v_Acc,Lane_ID,O_Zone,D_Zone,Int_ID,Section_ID,Direction,Movement,"
    "Preceding,Following,Space_Headway,Time_Headway,Location"
)


def _csv_line(tokens: list[str], location: str) -> str:
    c = dict(zip(NGSIM_COLUMNS, tokens, strict=True))
    c["v_length"] = c["v_Length"]
    extra = {"O_Zone": "", "D_Zone": "", "Int_ID": "", "Section_ID": "", "Direction": "2",
             "Movement": "", "Location": location}  # fmt: skip
    c.update(extra)
    return ",".join(c[name] for name in CSV_HEADER.split(","))


def _csv_file(tmp_path, lines, locations, name="ngsim.csv", crlf=False) -> str:
    body = [CSV_HEADER] + [_csv_line(t, loc) for t, loc in zip(lines, locations, strict=True)]
    end = "\r\n" if crlf else "\n"
    (tmp_path / name).write_bytes((end.join(body) + end).encode())
    return str(tmp_path / name)


@pytest.mark.parametrize("block_bytes", [4 << 20, 400], ids=["one_block", "many_blocks"])
@pytest.mark.parametrize("crlf", [False, True], ids=["lf", "crlf"])
def test_csv_variant_maps_columns_by_name_and_filters_location(tmp_path, monkeypatch, block_bytes, crlf):
    monkeypatch.setattr(ngsim.parse, "_BLOCK_BYTES", block_bytes)
    i80 = _lines(3, 6)
    us101 = [_row(v, f, Lane_ID=5) for v in (7, 8, 9) for f in range(20, 26)]
    lines = [x for pair in zip(i80, us101, strict=True) for x in pair]  # interleaved locations
    locations = ["i-80", '"us-101"'] * len(i80)
    path = _csv_file(tmp_path, lines, locations, crlf=crlf)

    expect = read_ngsim(_write_text(tmp_path / "i80.txt", i80)).rows
    table = read_ngsim(path)
    _assert_rows_equal(table.rows, expect)
    assert table.lines[:2].tolist() == [2, 4]  # header is line 1; i-80 rows are the even lines
    assert read_ngsim(path, location="US 101").n_vehicles == 3  # case and punctuation ignored
    assert read_ngsim(path, location=None).n_rows == len(lines)
    with pytest.raises(NgsimFormatError, match=r"no rows for location 'peachtree'.*'i-80' \(18 rows\)"):
        read_ngsim(path, location="peachtree")


def test_csv_bad_rows_count_the_header_line_and_ignore_other_locations(tmp_path):
    lines = _lines(2, 5) + [_row(9, 20, v_Class="x")]
    _set(lines, 6, "v_Length", "-2.0")
    path = _csv_file(tmp_path, lines, ["i-80"] * 10 + ["lankershim"])
    with pytest.raises(NgsimFormatError) as info:
        read_ngsim(path)
    assert (info.value.line, info.value.field) == (8, "v_Length")  # data line 7 + header
    table = read_ngsim(path, on_error="skip")  # the lankershim row's bad class is not ours
    assert table.skipped_reasons == {"non_positive_size": 1, "frame_gap": 1}
    # A short CSV line is a column-count error on its own line.
    text = (tmp_path / "ngsim.csv").read_text().splitlines()
    text[3] = text[3].rsplit(",", 2)[0]
    (tmp_path / "short.csv").write_text("\n".join(text) + "\n")
    with pytest.raises(NgsimFormatError, match="expected 25 columns, got 23") as info:
        read_ngsim(tmp_path / "short.csv")
    assert info.value.line == 4


def test_csv_header_must_name_every_column(tmp_path):
    path = tmp_path / "h.csv"
    path.write_text(CSV_HEADER.replace("Lane_ID", "Lane") + "\n")
    with pytest.raises(NgsimFormatError) as info:
        read_ngsim(path)
    assert (info.value.line, info.value.field) == (1, "Lane_ID")
    path.write_text(CSV_HEADER + "\n")
    with pytest.raises(NgsimFormatError, match="no data rows after the header"):
        read_ngsim(path)


def test_whitespace_file_with_header_and_quoted_csv(tmp_path):
    names = list(NGSIM_COLUMNS)[::-1]  # any column order, mapped by name
    lines = [t[::-1] for t in _lines(2, 3)]
    ws = read_ngsim(_write_text(tmp_path / "h.txt", lines, header=" ".join(names)))
    _assert_rows_equal(ws.rows, read_ngsim(_write_text(tmp_path / "p.txt", _lines(2, 3))).rows)
    quoted = tmp_path / "q.csv"
    quoted.write_text(
        ",".join(f'"{n}"' for n in NGSIM_COLUMNS) + "\n"
        + "".join(",".join(f'"{v}"' for v in t) + "\n" for t in _lines(2, 3))
    )  # fmt: skip
    _assert_rows_equal(read_ngsim(quoted).rows, ws.rows)


def test_time_range_selects_one_period(tmp_path):
    # Two recording periods reuse vehicle ids and frames (as in the portal CSV): duplicates...
    period_b = [_row(v, f, Global_Time=T0 + 3_600_000 + 100 * f) for v in (1, 2) for f in range(20, 25)]
    path = _csv_file(tmp_path, _lines(2, 5) + period_b, ["i-80"] * 20)
    with pytest.raises(NgsimFormatError, match="select one with time_range"):
        read_ngsim(path)
    # ...until one period is selected.
    table = read_ngsim(path, time_range=(T0 + 3_600_000, T0 + 4_500_000))
    assert table.n_rows == 10 and table.rows["global_time"].min() == T0 + 3_600_000 + 2000


# --------------------------------------------------------------------------------------------------
# Tracks in SI units and the world frame


def _track_table(tmp_path, local_x, local_y, v_length="15.0", first_frame=100, vid=1):
    lines = [
        _row(vid, first_frame + t, Local_X=f"{x:.3f}", Local_Y=f"{y:.3f}", v_Length=v_length)
        for t, (x, y) in enumerate(zip(local_x, local_y, strict=True))
    ]
    return read_ngsim(_write_text(tmp_path / f"track{vid}.txt", lines))


def test_straight_car_converts_to_world_frame_si_units(tmp_path):
    n = 8
    table = _track_table(tmp_path, [6.0] * n, [100.0 + 3.0 * t for t in range(n)])
    (track,) = to_tracks(table)
    assert track.vehicle_id == 1 and track.segment == 0 and len(track) == n
    np.testing.assert_array_equal(track.frames, np.arange(100, 100 + n))
    np.testing.assert_allclose(track.time, np.arange(100, 100 + n) * 0.1)
    np.testing.assert_allclose(track.front[0], [30.48, -1.8288])
    np.testing.assert_allclose(track.front[:, 0], 0.3048 * (100.0 + 3.0 * np.arange(n)))
    np.testing.assert_allclose(track.heading, np.tile([1.0, 0.0], (n, 1)))
    np.testing.assert_allclose(track.rear[0], [30.48 - 4.572, -1.8288])
    np.testing.assert_allclose(track.speed, 9.144)  # 30 ft/s from the positions
    np.testing.assert_allclose(track.logged_speed, 9.144)
    assert track.length == pytest.approx(4.572) and track.width == pytest.approx(6 * 0.3048)
    assert track.v_class == 2 and track.lane.tolist() == [2] * n
    np.testing.assert_allclose(track.states[0], [25.908, -1.8288, 1.0, 0.0, 9.144])


def test_lane_change_rotates_heading_and_rear_point(tmp_path):
    # 3 ft forward and 0.5 ft to the right (Local_X grows, world y falls) per frame.
    n = 6
    table = _track_table(tmp_path, [6.0 + 0.5 * t for t in range(n)], [100.0 + 3 * t for t in range(n)])
    (track,) = to_tracks(table)
    norm = np.hypot(3.0, 0.5)
    np.testing.assert_allclose(track.heading, np.tile([3.0 / norm, -0.5 / norm], (n, 1)))
    front2 = np.array([0.3048 * 106.0, -0.3048 * 7.0])
    np.testing.assert_allclose(track.front[2], front2)
    np.testing.assert_allclose(track.rear[2], front2 - 4.572 * np.array([3.0, -0.5]) / norm)
    np.testing.assert_allclose(track.speed, 0.3048 * norm / 0.1)


def test_heading_holds_when_stopped_and_starts_at_first_fast_move(tmp_path):
    # Creeps left slowly (0.3 ft = 0.09 m per frame, below 5 ft/s), drives straight fast, stops.
    xs = [6.0, 5.7, 5.4, 5.4, 5.4, 5.4, 5.4, 5.4]
    ys = [100.0, 100.0, 100.0, 104.0, 108.0, 108.05, 108.1, 108.1]
    table = _track_table(tmp_path, xs, ys)
    (track,) = to_tracks(table)
    h = track.heading
    np.testing.assert_allclose(h[0], [1.0, 0.0])  # first fast displacement (frame 2->3) is +x
    np.testing.assert_allclose(h[1], [0.0, 1.0])  # a slow but real move (0.09 m > 0.05 m) counts
    np.testing.assert_allclose(h[2:], np.tile([1.0, 0.0], (6, 1)))  # stops: the heading holds
    np.testing.assert_allclose(track.speed[-2:], 0.0)
    parked = _track_table(tmp_path, [6.0] * 4, [50.0] * 4, vid=2)
    np.testing.assert_allclose(to_tracks(parked)[0].heading, np.tile([1.0, 0.0], (4, 1)))


def test_smoothing_is_forward_aligned_rolling_mean(tmp_path):
    ys = [100.0, 101.0, 103.0, 106.0, 110.0, 115.0]
    xs = [6.0, 6.0, 6.3, 6.6, 6.9, 6.9]
    table = _track_table(tmp_path, xs, ys)
    (track,) = to_tracks(table, smoothing_window=3)
    assert len(track) == 4  # the last k-1 = 2 rows are dropped
    np.testing.assert_array_equal(track.frames, [100, 101, 102, 103])
    np.testing.assert_allclose(track.front[:, 0], 0.3048 * np.array([304, 310, 319, 331]) / 3)
    np.testing.assert_allclose(track.front[:, 1], -0.3048 * np.array([18.3, 18.9, 19.8, 20.4]) / 3)
    np.testing.assert_allclose(track.logged_speed, 9.144)
    step = np.diff(track.front, axis=0)
    np.testing.assert_allclose(track.speed[:3], np.hypot(step[:, 0], step[:, 1]) / 0.1)
    # Fewer than k+1 rows: dropped.
    short = _track_table(tmp_path, xs[:3], ys[:3], vid=2)
    assert to_tracks(short, smoothing_window=3) == []
    assert len(to_tracks(short, smoothing_window=2)) == 1
    with pytest.raises(ValueError):
        to_tracks(table, smoothing_window=0)


def test_gaps_split_a_vehicle_into_segments(tmp_path):
    lines = [_row(4, f) for f in (*range(10, 15), *range(18, 22))] + [_row(5, f) for f in range(10, 13)]
    table = read_ngsim(_write_text(tmp_path / "t.txt", lines), on_error="skip")
    assert table.n_gaps == 1 and table.skipped_reasons == {"frame_gap": 1}
    # By default the 3 missing frames are filled (tests/cosim/test_ngsim_hostile.py); without filling
    # the gap splits the vehicle.
    (filled, _) = to_tracks(table)
    assert len(filled) == 12 and filled.filled.tolist() == [False] * 5 + [True] * 3 + [False] * 4
    tracks = to_tracks(table, max_fill_frames=0)
    assert [(t.vehicle_id, t.segment, t.frames[0], len(t)) for t in tracks] == [
        (4, 0, 10, 5),
        (4, 1, 18, 4),
        (5, 0, 10, 3),
    ]
    assert tracks[1].time[0] == pytest.approx(18 * FRAME_DT)
    # Smoothing works per segment: k=4 keeps only the segments with >= 5 rows.
    assert [(t.vehicle_id, t.segment) for t in to_tracks(table, smoothing_window=4, max_fill_frames=0)] == [
        (4, 0)
    ]


def test_to_tracks_accepts_raw_rows_and_rejects_duplicates():
    rows = _rows(2, 5)
    assert [len(t) for t in to_tracks(rows)] == [5, 5]
    with pytest.raises(ValueError, match="duplicate"):
        to_tracks(rows[[0, 1, 1, 2]])


def test_vehicle_size_is_the_median_of_its_rows(tmp_path):
    lines = [_row(1, 10 + i, v_Length=length) for i, length in enumerate(["14.0", "15.0", "20.0"])]
    (track,) = to_tracks(read_ngsim(_write_text(tmp_path / "t.txt", lines)))
    assert track.length == pytest.approx(15.0 * FOOT)


def test_slot_name():
    assert slot_name("data/i80/trajectories-0500-0515.txt") == "0500-0515"
    assert slot_name("trajectories-0400-0415.csv.gz") == "0400-0415"
    assert slot_name("recording.txt") is None
    assert slot_name("run-12345-67890.txt") is None


# --------------------------------------------------------------------------------------------------
# Speed


def _slot_rows(n_vehicles: int, n_frames: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    n = n_vehicles * n_frames
    rows = np.zeros(n, dtype=NGSIM_DTYPE)
    rows["vehicle_id"] = np.repeat(np.arange(1, n_vehicles + 1), n_frames)
    start = np.repeat(rng.integers(0, 8000, n_vehicles), n_frames)
    rows["frame_id"] = start + np.tile(np.arange(n_frames), n_vehicles)
    rows["total_frames"] = n_frames
    rows["global_time"] = T0 + 100 * rows["frame_id"]
    # Plausible motion (ngsim.Plausibility): each vehicle drives along its lane at its own speed
    # (2-3.2 ft per frame) with small lateral wobble and speed noise.
    step = np.repeat(rng.uniform(2.0, 3.0, n_vehicles), n_frames) + rng.uniform(0, 0.2, n)
    local_y = np.cumsum(step).reshape(n_vehicles, n_frames)
    local_y -= local_y[:, :1] - rng.uniform(0, 100, (n_vehicles, 1))
    rows["local_x"] = np.round(np.repeat(rng.uniform(0, 80, n_vehicles), n_frames) + rng.uniform(0, 1, n), 3)
    rows["local_y"] = np.round(local_y.ravel(), 3)
    rows["global_x"] = np.round(6042000 + rng.uniform(0, 1000, n), 3)
    rows["global_y"] = np.round(2133000 + rng.uniform(0, 1000, n), 3)
    rows["v_length"], rows["v_width"], rows["v_class"] = 14.5, 6.0, 2
    rows["v_vel"] = np.round(step / FRAME_DT + rng.uniform(-1, 1, n), 2)
    rows["v_acc"] = np.round(rng.uniform(-11, 11, n), 2)
    rows["lane_id"] = rng.integers(1, 8, n)
    rows["preceding"] = rng.integers(0, n_vehicles, n)
    rows["following"] = rng.integers(0, n_vehicles, n)
    rows["space_headway"] = np.round(rng.uniform(0, 300, n), 2)
    rows["time_headway"] = np.round(rng.uniform(0, 20, n), 2)
    return rows


@pytest.mark.slow
def test_a_full_slot_reads_in_under_ten_seconds(tmp_path):
    rows = _slot_rows(2000, 500)  # 1e6 rows, ~100 MB: one 15-minute I-80 slot
    path = tmp_path / "trajectories-0500-0515.txt"
    t0 = time.perf_counter()
    write_ngsim(path, rows)
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    table = read_ngsim(path)
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    tracks = to_tracks(table, smoothing_window=15)
    t_tracks = time.perf_counter() - t0
    size = path.stat().st_size / 1e6
    print(f"\n{len(rows):,} rows, {size:.0f} MB: write {t_write:.2f} s, read {t_read:.2f} s, "
          f"to_tracks(k=15) {t_tracks:.2f} s")  # fmt: skip
    assert table.n_rows == len(rows) and len(tracks) == 2000
    _assert_rows_equal(table.rows, rows)
    assert t_read < 10.0


def test_a_gzipped_portal_style_csv_keeps_the_location_filter(tmp_path):
    path = tmp_path / "portal.csv.gz"
    body = [CSV_HEADER] + [_csv_line(t, "i-80") for t in _lines(2, 3)]
    body += [_csv_line(t, "us-101") for t in _lines(1, 3)]
    path.write_bytes(gzip.compress(("\n".join(body) + "\n").encode()))
    assert read_ngsim(path).n_rows == 6
