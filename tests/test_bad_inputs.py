"""Every class of bad data or file input gets one clear line (issue 11): a table of input -> expected error.

Each case builds its bad input in tmp_path and names the check it goes through:

- "check": `make_dataset.py check FILE` -> exit 2, exactly one line on stderr naming the file;
- "world": `World(data_dir).log(slot)`, what run_cosim / evaluate / the env read a `--data` slot with ->
  `InputError` whose message is one line naming the file;
- "record": `make_dataset.py record --out ...` -> exit 2 with one line, before any simulation (a
  simulation would take seconds; `record` is replaced by a function that fails the test);
- "cache": `default_slot_path` with $I80_COSIM_CACHE pointing at an unusable place -> `InputError`.

Results files are not bad input: a torn, garbage or non-UTF-8 line is skipped (the last one silently),
so resume keeps working (`test_a_results_file_with_a_bad_last_line_still_resumes`; more in
tests/cosim/runtime/test_results.py).
"""

from __future__ import annotations

import gzip
import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import InputError
from cosim.ngsim import NGSIM_COLUMNS, NGSIM_DTYPE, write_ngsim
from cosim.sim.network import DEFAULT_NET

REPO = Path(__file__).resolve().parents[1]
SLOT = "0500-0515"
SLOT_FILE = f"trajectories-{SLOT}.txt"


def _make_dataset():
    """The command of scripts/make_dataset.py (cosim.cli.make_dataset)."""
    from cosim.cli import make_dataset

    return make_dataset


def _rows(n_vehicles: int = 3, n_frames: int = 30) -> np.ndarray:
    """Plausible NGSIM rows: vehicles driving along lanes 1-3 at 30 ft/s."""
    n = n_vehicles * n_frames
    rows = np.zeros(n, dtype=NGSIM_DTYPE)
    vid = np.repeat(np.arange(1, n_vehicles + 1), n_frames)
    fr = np.tile(np.arange(n_frames), n_vehicles) + 1
    rows["vehicle_id"], rows["frame_id"], rows["total_frames"] = vid, fr, n_frames
    rows["global_time"] = 1113436800000 + 100 * (fr - 1)
    rows["local_x"] = 6.0 + 12.0 * (vid - 1)
    rows["local_y"] = 10.0 + 3.0 * fr
    rows["v_length"], rows["v_width"], rows["v_class"], rows["v_vel"] = 15.0, 6.0, 2, 30.0
    rows["lane_id"] = vid
    rows["time_headway"] = 9999.99
    return rows


def _good_text() -> str:
    lines = []
    for r in _rows().tolist():
        lines.append(" ".join(str(v) if isinstance(v, int) else f"{v:.3f}" for v in r))
    return "\n".join(lines) + "\n"


def _edit(text: str, line: int, column: str, value: str) -> str:
    lines = text.splitlines()
    fields = lines[line - 1].split()
    fields[NGSIM_COLUMNS.index(column)] = value
    lines[line - 1] = " ".join(fields)
    return "\n".join(lines) + "\n"


def _write(d: Path, content: str | bytes, name: str = SLOT_FILE) -> Path:
    path = d / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def _with_sidecar(d: Path, cut: bool) -> Path:
    """A recording-like slot file with its sidecar; `cut` truncates the file afterwards, else the
    sidecar is made unreadable."""
    path = write_ngsim(d / SLOT_FILE, _rows())
    meta = {"slot": SLOT, "trajectories_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    (d / f"trajectories-{SLOT}.json").write_text(json.dumps(meta) if cut else "{not json")
    if cut:
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    return path


# name: (check, make the input in tmp_path -> the path the message must name, part of the message)
CASES = {
    # -- whole files
    "empty": ("check", lambda d: _write(d, ""), "file is empty"),
    "blank_lines_only": ("world", lambda d: _write(d, "\n \n\t\n"), "file is empty"),
    "header_only": ("check", lambda d: _write(d, ",".join(NGSIM_COLUMNS) + "\n"),
                    "no data rows after the header"),
    "header_only_world": ("world", lambda d: _write(d, " ".join(NGSIM_COLUMNS) + "\n"),
                          "no data rows after the header"),
    "all_rows_bad": ("world", lambda d: _write(d, _good_text().replace(" 15.000 6.000 ", " -1.000 6.000 ")),
                     r"no valid rows \(non_positive_size: 90\)"),
    "all_rows_bad_check": ("check", lambda d: _write(d, _good_text().replace(" 2 30.000 ", " 9 30.000 ")),
                           r":1: field v_Class: must be a vehicle class"),
    "no_long_track": ("world", lambda d: write_ngsim(d / SLOT_FILE, _rows(3, 10)),
                      "no vehicle has 16 consecutive frames"),
    "missing_slot_file": ("world", lambda d: d / SLOT_FILE, "no trajectories file for slot"),
    "a_directory": ("check", lambda d: (d / "dir.txt").mkdir() or d / "dir.txt", "Is a directory"),
    # -- binary or compressed (issue 11 item 4)
    "random_bytes": ("check", lambda d: _write(d, np.random.default_rng(0).bytes(4096)), "binary data"),
    "random_bytes_world": ("world", lambda d: _write(d, np.random.default_rng(1).bytes(100)), "binary data"),
    "truncated_gz": ("check", lambda d: _write(d, gzip.compress(_good_text().encode())[:200], "t.txt.gz"),
                     "corrupt or truncated gzip file"),
    "zip": ("check", lambda d: _write(d, b"PK\x03\x04\x14\x00" + bytes(50), "t.zip"), "a zip archive"),
    # -- implausible rows (issue 11 item 3): `check` fails, the world skips them with a warning
    "local_y_1e30": ("check", lambda d: _write(d, _edit(_good_text(), 7, "Local_Y", "1e30")),
                     ":7: field Local_Y: outside the study area"),
    "local_x_far": ("check", lambda d: _write(d, _edit(_good_text(), 3, "Local_X", "-400.0")),
                    ":3: field Local_X: outside the study area"),
    "speed": ("check", lambda d: _write(d, _edit(_good_text(), 8, "v_Vel", "1000.0")),
              ":8: field v_Vel: implausible speed"),
    "acceleration": ("check", lambda d: _write(d, _edit(_good_text(), 9, "v_Acc", "500.0")),
                     ":9: field v_Acc: implausible acceleration"),
    "jump": ("check", lambda d: _write(d, _edit(_good_text(), 30, "Local_Y", "700.0")),
             ":30: field Local_Y: vehicle 1 moves"),
    "speed_step": ("check", lambda d: _write(d, _edit(_good_text(), 60, "v_Vel", "80.0")),
                   ":60: field v_Vel: vehicle 2: v_Vel goes from 30 to 80"),
    # -- a recording cut short, its sidecar intact (issue 11 item 9)
    "truncated_recording": ("world", lambda d: _with_sidecar(d, cut=True),
                            "does not match the sha256 in its sidecar"),
    "truncated_recording_check": ("check", lambda d: _with_sidecar(d, cut=True),
                                  "does not match the sha256 in its sidecar"),
    "unreadable_sidecar": ("world", lambda d: _with_sidecar(d, cut=False).with_suffix(".json"),
                           "unreadable sidecar"),
    # -- output and cache places
    "record_onto_existing_file": ("record", lambda d: _write(d, _good_text()), "exists; pass --force"),
    "record_out_is_a_file": ("record", lambda d: _write(d, "x", "plain-file"), "must be a directory"),
    "record_unwritable_dir": ("record", lambda d: _write(d, "x", "plain-file") / "sub", "cannot write here"),
    "cache_unwritable": ("cache", lambda d: _write(d, "x", "plain-file") / "cache",
                         "cache directory not writable"),
}


def _one_line(text: str) -> str:
    assert text.count("\n") <= 1 and "Traceback" not in text, text
    return text.strip()


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_one_clear_line(name, tmp_path, monkeypatch, capsys):
    check, make, message = CASES[name]
    target = make(tmp_path)
    if check == "check":
        assert _make_dataset().main(["check", str(target)]) == 2
        line = _one_line(capsys.readouterr().err)
    elif check == "record":
        md = _make_dataset()
        monkeypatch.setattr("cosim.record.record", lambda *a, **k: pytest.fail("simulated before --out"))
        out = target if target.name in ("plain-file", "sub") else target.parent
        assert md.main(["record", "--slot", SLOT, "--minutes", "0.1", "--out", str(out), "--quiet"]) == 2
        line = _one_line(capsys.readouterr().err)
    elif check == "world":
        from cosim.runtime.world import World

        with pytest.raises(InputError) as info:
            World(tmp_path).log(SLOT)
        line = _one_line(str(info.value))
    else:
        from cosim import record

        monkeypatch.setenv(record.CACHE_ENV, str(target))
        # default_slot_path calls the recorder where it is imported, in cosim.record.cache.
        monkeypatch.setattr(record.cache, "record",
                            lambda *a, **k: pytest.fail("simulated into an unusable cache"))
        with pytest.raises(InputError) as info:
            record.default_slot_path(SLOT, minutes=0.1)
        line = _one_line(str(info.value))
    assert str(target) in line
    assert re.search(message, line), line


def test_implausible_rows_are_skipped_with_a_warning_by_the_world(tmp_path):
    rows = _rows(3, 40)
    path = write_ngsim(tmp_path / SLOT_FILE, rows)
    text = _edit(path.read_text(), 75, "Local_Y", "1e30")
    path.write_text(text)
    from cosim.runtime.world import World

    world = World(tmp_path)
    with pytest.warns(UserWarning, match=r"skipped 1 bad rows.*out_of_area.*:75: field Local_Y"):
        log = world.log(SLOT)
    assert np.all(np.abs(np.concatenate([t.front for t in log.tracks.values()])) < 1000.0)


@pytest.mark.parametrize("content", ["missing", "truncated", "not_a_net"])
def test_a_bad_net_file_names_build_net(tmp_path, content):
    from cosim.runtime.world import World

    net = tmp_path / "i80.net.xml"
    if content == "truncated":
        data = DEFAULT_NET.read_bytes()
        net.write_bytes(data[: len(data) // 2])
    elif content == "not_a_net":
        net.write_text("<net></net>\n")
    with pytest.raises(InputError) as info:
        World(tmp_path, net_file=net)
    line = _one_line(str(info.value))
    assert str(net) in line and "make_dataset.py build-net" in line


def test_record_with_a_bad_net_stops_before_simulating(tmp_path, monkeypatch, capsys):
    md = _make_dataset()
    monkeypatch.setattr("cosim.record.record", lambda *a, **k: pytest.fail("simulated with a bad net"))
    net = tmp_path / "none.net.xml"
    assert md.main(["record", "--out", str(tmp_path), "--net", str(net), "--quiet"]) == 2
    assert "make_dataset.py build-net" in _one_line(capsys.readouterr().err)


def test_build_net_with_missing_sources_exits_2(tmp_path, capsys):
    assert _make_dataset().main(["build-net", "--sources", str(tmp_path), "--out-dir", str(tmp_path)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line == f"{tmp_path / 'i80.nod.xml'}: network source file missing"


def test_the_script_itself_exits_2_with_one_line(tmp_path):
    bad = _write(tmp_path, np.random.default_rng(2).bytes(2000))
    out = subprocess.run([sys.executable, str(REPO / "scripts" / "make_dataset.py"), "check", str(bad)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stdout == ""
    assert _one_line(out.stderr).startswith(f"{bad}:") and "binary data" in out.stderr


def test_a_results_file_with_a_bad_last_line_still_resumes(tmp_path):
    from cosim.runtime.results import EpisodeKey, EpisodeResult, append_result, completed_ids

    out = tmp_path / "r.jsonl"
    key = EpisodeKey(SLOT, 31, "idm", "replay", 0, 5, data_hash="0" * 16, net_hash="1" * 16)
    append_result(out, EpisodeResult.failed(key, "x"))
    with open(out, "ab") as fh:
        fh.write(b'{"slot": "\xff\xfe')  # a kill mid-write, or a stray byte
    assert completed_ids(out) == {EpisodeResult.failed(key, "x").key_id()}


def _fifo(d: Path) -> Path:
    import os

    os.mkfifo(d / "fifo")
    return d / "fifo"


def _socket(d: Path) -> Path:
    import socket

    s = socket.socket(socket.AF_UNIX)
    s.bind(str(d / "sock"))  # the file stays after the socket closes
    s.close()
    return d / "sock"


def _link(d: Path, target: str, name: str = "link") -> Path:
    (d / name).symlink_to(target)
    return d / name


def _loop(d: Path) -> Path:
    _link(d, str(d / "b"), "a")
    return _link(d, str(d / "a"), "b")


OUT_CASES = {
    # Issue 16 item 1: each of these passed the check; /dev/full was then read without end (21.6 GB),
    # a FIFO hung the run, the links failed with a traceback after the episode had run.
    "device": (lambda d: Path("/dev/full"), "is a character device"),
    "fifo": (_fifo, "is a FIFO"),
    "socket": (_socket, "is a socket"),
    "dangling_symlink": (lambda d: _link(d, str(d / "nowhere.jsonl")), "a dangling symlink"),
    "symlink_loop": (_loop, "a symlink loop"),
    "dir_through_a_dangling_link": (lambda d: _link(d, str(d / "nowhere")) / "r.jsonl", "dangling symlink"),
    "parent_is_a_file": (lambda d: _write(d, "x", "plain") / "r.jsonl", "not a directory"),
    "directory": (lambda d: d, "is a directory"),
}


@pytest.mark.parametrize("name", sorted(OUT_CASES))
def test_out_must_be_a_regular_file_or_absent(name, tmp_path, monkeypatch, capsys):
    make, expected = OUT_CASES[name]
    out = make(tmp_path)
    from cosim.cli import run_cosim as module

    monkeypatch.setattr("cosim.eval.evaluate.run_batch",
                        lambda *a, **k: pytest.fail("ran before checking --out"))
    assert module.main(["--controller", "idm", "--out", str(out), "--quiet"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"error: --out {out}: ") and expected in line, line


def test_out_may_be_a_symlink_to_a_regular_file_or_in_a_new_directory(tmp_path):
    from cosim.runtime.specs import check_out

    _write(tmp_path, "", "r.jsonl")
    check_out(str(_link(tmp_path, str(tmp_path / "r.jsonl"))))
    check_out(str(tmp_path / "new" / "sub" / "r.jsonl"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "r.jsonl"]  # probes removed, nothing made


def test_out_on_a_full_disk_is_refused_before_anything_runs(tmp_path):
    # Issue 16 item 1: on a full disk the episode ran, then the write failed with a traceback (exit 1).
    # A 64 KiB tmpfs, filled; needs the right to mount (root in a container), else skipped.
    from cosim.errors import InputError
    from cosim.runtime.specs import check_out

    mnt = tmp_path / "full"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        import os

        fd = os.open(mnt / "fill", os.O_WRONLY | os.O_CREAT)
        try:
            while os.write(fd, b"\0" * 4096):
                pass
        except OSError:
            pass  # full
        finally:
            os.close(fd)
        for out in (mnt / "r.jsonl", mnt / "fill"):
            with pytest.raises(InputError, match="No space left on device"):
                check_out(str(out))
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
