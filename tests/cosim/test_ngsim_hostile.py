"""Hostile NGSIM input (issue 16, items 2, 3, 9 and 11): bad cells, reused ids, concatenated recordings,
files too large for memory, inconsistent Global_Time / Total_Frames, and how warnings are printed.

Files are built from `_vehicle` rows (plausible motion, consistent Global_Time and Total_Frames) with
`write_ngsim`, then edited by hand where the writer would refuse the edit.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

from cosim import ngsim
from cosim.errors import InputError, one_line_warnings
from cosim.ngsim import NGSIM_COLUMNS, NGSIM_DTYPE, NgsimWarning, read_ngsim, to_tracks, write_ngsim
from cosim.runtime.world import SMOOTHING_WINDOW, World

REPO = Path(__file__).resolve().parents[2]
SLOT = "0500-0515"
T0 = 1113433135300  # Global_Time of frame 0 [ms]


def _vehicle(vid: int, first_frame: int, n: int, local_y0: float = 0.0, lane: int = 2) -> np.ndarray:
    """(n,) rows of one car at 40 ft/s along its lane from Local_Y = local_y0, frames first_frame.."""
    rows = np.zeros(n, dtype=NGSIM_DTYPE)
    rows["vehicle_id"], rows["total_frames"] = vid, n
    rows["frame_id"] = np.arange(first_frame, first_frame + n)
    rows["global_time"] = T0 + 100 * rows["frame_id"]
    rows["local_x"] = 6.0 + 12.0 * (lane - 1)
    rows["local_y"] = np.round(local_y0 + 4.0 * np.arange(n), 3)
    rows["v_length"], rows["v_width"], rows["v_class"], rows["v_vel"] = 15.0, 6.0, 2, 40.0
    rows["lane_id"] = lane
    rows["time_headway"] = 9999.99
    return rows


def _slot_file(d: Path, rows: np.ndarray, allow_gaps: bool = False) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    return write_ngsim(d / f"trajectories-{SLOT}.txt", rows, allow_gaps=allow_gaps)


def _edit(path: Path, line: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines()
    fields = lines[line - 1].split()
    fields[NGSIM_COLUMNS.index(column)] = value
    lines[line - 1] = " ".join(fields)
    path.write_text("\n".join(lines) + "\n")


def _log(d: Path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = World(d).log(SLOT)
    return log, [str(w.message) for w in caught]


# --------------------------------------------------------------------------------------------------
# Item 2: no real car silently vanishes


def test_an_inf_cell_costs_only_its_row_not_seconds_of_the_car(tmp_path):
    rows = np.concatenate([_vehicle(1, 1, 300), _vehicle(2, 1, 300, lane=3)])
    path = _slot_file(tmp_path, rows)
    _edit(path, 300 + 100, "Local_Y", "inf")  # vehicle 2, frame 100
    log, caught = _log(tmp_path)
    # Both cars keep every frame but the smoothing window's tail; the bad row is interpolated.
    assert sorted(log.tracks) == [1, 2]
    track = log.tracks[2]
    assert track.frames[0] == 1 and len(track) == 300 - (SMOOTHING_WINDOW - 1)
    assert np.all(np.diff(track.frames) == 1) and track.filled.tolist().count(True) == 1
    assert track.filled[99] and track.front[99, 0] == pytest.approx(ngsim.FOOT * 4.0 * (99 + 7), abs=0.01)
    (warning,) = [w for w in caught if "skipped" in w]
    assert "skipped 1 bad rows" in warning and "'non_finite': 1" in warning
    assert ":400: field Local_Y" in warning
    assert "1 missing frames interpolated" in warning and "0 track pieces" in warning


def test_an_id_reused_after_the_vehicle_left_is_two_vehicles(tmp_path):
    # Vehicle 1 drives through (frames 1-300), leaves; a later car gets id 1 again (frames 400-699).
    rows = np.concatenate([_vehicle(1, 1, 300), _vehicle(1, 400, 300, lane=4), _vehicle(2, 1, 300, lane=3)])
    rows["total_frames"][:600] = 600  # NGSIM would count the reused id's rows together
    _slot_file(tmp_path, rows, allow_gaps=True)
    log, caught = _log(tmp_path)
    second = 1 + ngsim.SEGMENT_ID_STRIDE
    assert sorted(log.tracks) == [1, 2, second]
    # "Vehicle 1" is the first car; the second keeps its frames under its own id.
    assert log.tracks[1].frames[0] == 1 and log.tracks[second].frames[0] == 400
    assert len(log.tracks[second]) == 300 - (SMOOTHING_WINDOW - 1) and log.tracks[second].ngsim_id == 1
    assert set(log.at(450).vehicle_id.tolist()) == {second}
    (warning,) = [w for w in caught if "skipped" in w]
    assert "'frame_gap': 1" in warning
    assert "1 track pieces after a gap replayed as separate vehicles" in warning


def test_to_tracks_fills_short_plausible_gaps_and_splits_the_rest():
    car = _vehicle(7, 10, 40)
    gappy = car[np.r_[0:10, 13:40]]  # frames 20-22 missing: filled
    (track,) = to_tracks(gappy)
    assert len(track) == 40 and np.flatnonzero(track.filled).tolist() == [10, 11, 12]
    np.testing.assert_allclose(track.front, to_tracks(car)[0].front)
    assert track.lane.tolist() == car["lane_id"].tolist()
    # Too long a gap, or a jump no car makes, splits: separate vehicles with distinct ids.
    far = car[np.r_[0:10, 25:40]]
    jump = car.copy()
    jump["local_y"][20:] += 900.0
    for rows in (far, jump[np.r_[0:18, 20:40]]):
        tracks = ngsim.separate_vehicles(to_tracks(rows))
        assert [(t.vehicle_id, t.segment, t.ngsim_id) for t in tracks] == [
            (7, 0, 7), (7 + ngsim.SEGMENT_ID_STRIDE, 1, 7)
        ]  # fmt: skip
    assert len(to_tracks(gappy, max_fill_frames=2)) == 2
    with pytest.raises(ValueError, match="outside"):
        ngsim.separate_vehicles(to_tracks(_vehicle(ngsim.SEGMENT_ID_STRIDE, 1, 3)))


def _concatenated(tmp_path: Path) -> Path:
    a = np.concatenate([_vehicle(1, 1, 300), _vehicle(2, 20, 300, lane=3)])
    b = np.concatenate([_vehicle(1, 5, 300, lane=4), _vehicle(2, 30, 300, lane=5)])
    pa, pb = write_ngsim(tmp_path / "a.txt", a), write_ngsim(tmp_path / "b.txt", b)
    d = tmp_path / "data"
    d.mkdir()
    (d / f"trajectories-{SLOT}.txt").write_text(pa.read_text() + pb.read_text())
    return d


def test_concatenated_recordings_are_refused_by_the_episode_path_as_by_check(tmp_path, load_script):
    d = _concatenated(tmp_path)
    path = d / f"trajectories-{SLOT}.txt"
    with pytest.raises(InputError) as strict:
        read_ngsim(path)
    with pytest.raises(InputError) as world:
        World(d).log(SLOT)
    assert str(world.value) == str(strict.value)
    assert str(world.value).startswith(f"{path}:601: field Frame_ID: duplicate row for vehicle 1 at frame 5")
    assert "concatenated" in str(world.value) and "\n" not in str(world.value)


def test_an_exact_repeat_of_a_row_is_still_a_skipped_row(tmp_path):
    path = _slot_file(tmp_path, _vehicle(1, 1, 30))
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:10] + [lines[4]] + lines[10:]) + "\n")
    table = read_ngsim(path, on_error="skip")
    assert table.skipped_reasons == {"duplicate": 1} and table.n_rows == 30


def test_run_cosim_refuses_concatenated_recordings_with_the_check_line(tmp_path):
    d = _concatenated(tmp_path)
    check = _script("make_dataset.py", "check", str(d / f"trajectories-{SLOT}.txt"))
    run = _script("run_cosim.py", "--data", str(d), "--episodes", "1")
    assert check.returncode == 2 and run.returncode == 2, run.stderr
    assert run.stderr.strip().splitlines() == [f"error: {check.stderr.strip()}"]


# --------------------------------------------------------------------------------------------------
# Item 3: files too large for the memory at hand


def test_a_file_larger_than_available_memory_is_refused_before_reading(tmp_path, monkeypatch):
    path = _slot_file(tmp_path, _vehicle(1, 1, 300))
    monkeypatch.setattr(ngsim.reader, "available_memory", lambda: (20_000, "MemAvailable"))
    with pytest.raises(InputError) as exc:
        read_ngsim(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: too large to read here: ") and "available (MemAvailable)" in msg
    assert "\n" not in msg
    monkeypatch.setattr(ngsim.reader, "available_memory", lambda: (10**9, "MemAvailable"))
    assert read_ngsim(path).n_rows == 300


def _run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def test_under_an_address_space_cap_the_refusal_is_one_line_not_a_memory_error(tmp_path):
    path = tmp_path / "big.txt"
    write_ngsim(path, np.concatenate([_vehicle(v, 1, 400, lane=1 + v % 6) for v in range(1, 401)]))
    # The cap leaves 40 MB beyond what the process has mapped: less than the read of ~17 MB needs.
    out = _run_python(f"""
        import resource, sys
        from pathlib import Path
        from cosim.errors import InputError
        from cosim.ngsim import read_ngsim
        vm = next(int(ln.split()[1]) * 1024 for ln in Path("/proc/self/status").read_text().splitlines()
                  if ln.startswith("VmSize:"))
        resource.setrlimit(resource.RLIMIT_AS, (vm + 40 * 2**20, resource.RLIM_INFINITY))
        try:
            read_ngsim({str(path)!r})
        except InputError as exc:
            print(exc)
    """)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f"{path}: too large to read here: ") and "ulimit -v" in out.stdout


def test_the_peak_memory_of_a_read_stays_under_the_estimate(tmp_path):
    path = tmp_path / "slot.txt"
    write_ngsim(path, np.concatenate([_vehicle(v, 1, 450, lane=1 + v % 6) for v in range(1, 401)]))
    (tmp_path / "bad.txt").write_text(path.read_text().replace(" 40.000 ", " inf ", 1))
    for name, mode in (("slot.txt", "raise"), ("bad.txt", "skip")):
        out = _run_python(f"""
            import os
            from cosim.ngsim import read_ngsim
            def status(key):  # [bytes]
                lines = open("/proc/self/status").read().splitlines()
                return next(int(ln.split()[1]) * 1024 for ln in lines if ln.startswith(key))
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # resets the peak (VmHWM) to the current resident size: the imports' peak goes
            base = status("VmRSS:")
            table = read_ngsim({str(tmp_path / name)!r}, on_error={mode!r})
            print(status("VmHWM:") - base, os.path.getsize({str(tmp_path / name)!r}))
        """)
        assert out.returncode == 0, out.stderr
        peak, size = (int(x) for x in out.stdout.split())
        # The old reader peaked at 6 times the text here (5.2 on a 120 MB file), ~2.2 now.
        assert peak < ngsim.MEMORY_FACTOR * size + ngsim.MEMORY_OVERHEAD, (name, peak / size)


# --------------------------------------------------------------------------------------------------
# Item 9: Global_Time and Total_Frames


@pytest.mark.parametrize("on_error", ["raise", "skip"])
def test_global_time_off_the_frame_clock_is_a_warning_with_line_and_count(tmp_path, on_error):
    path = _slot_file(tmp_path, np.concatenate([_vehicle(1, 1, 30), _vehicle(2, 1, 30, lane=3)]))
    _edit(path, 12, "Global_Time", str(T0 + 100 * 12 + 5))
    _edit(path, 40, "Global_Time", str(T0))
    with pytest.warns(NgsimWarning) as caught:
        table = read_ngsim(path, on_error=on_error)
    (msg,) = [str(w.message) for w in caught]
    assert msg.startswith(f"{path}:12: field Global_Time: 2 rows off the file's clock of 100 ms per frame")
    assert table.notes == {"global_time": msg} and table.n_rows == 60


@pytest.mark.parametrize("on_error", ["raise", "skip"])
def test_total_frames_not_the_row_count_is_a_warning_with_line_and_count(tmp_path, on_error):
    rows = np.concatenate([_vehicle(1, 1, 30), _vehicle(2, 1, 30, lane=3), _vehicle(3, 1, 30, lane=4)])
    rows["total_frames"][30:] = 31
    path = _slot_file(tmp_path, rows)
    with pytest.warns(NgsimWarning) as caught:
        table = read_ngsim(path, on_error=on_error)
    (msg,) = [str(w.message) for w in caught]
    assert msg.startswith(f"{path}:31: field Total_Frames: 2 of 3 vehicles have a Total_Frames that is not")
    assert "vehicle 2 has Total_Frames 31 and 30 rows" in msg and set(table.notes) == {"total_frames"}


def test_a_skipped_row_still_counts_for_its_vehicles_total_frames(tmp_path):
    path = _slot_file(tmp_path, _vehicle(1, 1, 30))
    _edit(path, 10, "v_Width", "0")
    with warnings.catch_warnings():
        warnings.simplefilter("error", NgsimWarning)
        table = read_ngsim(path, on_error="skip")
    assert table.skipped_reasons == {"non_positive_size": 1, "frame_gap": 1} and table.notes == {}


def test_check_warns_in_one_line_and_keeps_exit_0(tmp_path):
    path = _slot_file(tmp_path, _vehicle(1, 1, 30))
    _edit(path, 7, "Global_Time", "0")
    out = _script("make_dataset.py", "check", str(path))
    assert out.returncode == 0, out.stderr
    assert out.stderr.splitlines() == [
        f"warning: {path}:7: field Global_Time: 1 rows off the file's clock of 100 ms per frame "
        f"(Global_Time = {T0} + 100 * Frame_ID); first: vehicle 1 frame 7 has 0, expected {T0 + 700} "
        "(not used by the episode)"
    ]


def test_a_recording_has_consistent_global_time_and_total_frames(tmp_path):
    from cosim.record import record, write_recording

    txt, _ = write_recording(record(SLOT, minutes=0.3, seed=1), tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", NgsimWarning)
        table = read_ngsim(txt)
    assert table.notes == {} and table.n_gaps == 0


# --------------------------------------------------------------------------------------------------
# Item 11: one line per warning


def _script(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "scripts" / name), *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_one_line_warnings_prints_warning_colon_message(capsys):
    saved = warnings.showwarning
    try:
        one_line_warnings()
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.warn("a.txt:3: field Global_Time:\n  off", NgsimWarning, stacklevel=1)
    finally:
        warnings.showwarning = saved
    assert capsys.readouterr().err == "warning: a.txt:3: field Global_Time: off\n"


def test_run_cosim_prints_a_data_warning_and_the_error_as_one_line_each(tmp_path):
    # A bad row (skipped, warned about), and no vehicle that makes an episode (the error).
    path = _slot_file(tmp_path, np.concatenate([_vehicle(1, 1, 40), _vehicle(2, 1, 40, lane=3)]))
    _edit(path, 5, "v_Length", "-3.0")
    out = _script("run_cosim.py", "--data", str(tmp_path), "--episodes", "1")
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 2, out.stderr
    assert lines[0].startswith(f"warning: {path}: skipped 1 bad rows") and lines[1].startswith("error: ")
