"""A batch and its processes (issue 16 items 4 and 6): pool workers die with the parent, an interrupt is
one line and exit 128 + the signal, and two runs on one results file never run an episode twice.

Each test runs scripts/run_cosim.py as a subprocess on the bundled slot (~10-30 s each on two cores).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
RUN = [sys.executable, str(REPO / "scripts" / "run_cosim.py"), "--controller", "idm", "--max-steps", "50",
       "--quiet"]

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def _stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name (state, ppid, ...); None if gone or a zombie."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if fields[0] in ("Z", "X") else fields


def _children(pid: int) -> dict[int, str]:
    """Live child processes of `pid`: pid -> command line."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit() and (st := _stat(int(d))) is not None and int(st[1]) == pid:
            try:
                out[int(d)] = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                pass
    return out


def _start(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, Path, Path]:
    # Files, not pipes: an orphaned worker would hold a pipe open and hang the test instead of failing it.
    stdout, stderr = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    # SIGINT back to its default in the child, as a terminal's foreground job has it: a shell that starts
    # the suite in the background (`make test &`, nohup, many CI runners) leaves SIGINT ignored, the
    # child inherits that, and Python then keeps ignoring it by design (an rc-0 run with no stderr).
    with open(stdout, "w") as so, open(stderr, "w") as se:
        proc = subprocess.Popen([*RUN, *args], stdout=so, stderr=se, cwd=REPO,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    return proc, stdout, stderr


def _workers_started(proc: subprocess.Popen, n: int, timeout: float = 90.0) -> dict[int, str]:
    """The parent's children once `n` pool workers run (the resource tracker among them if any)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        kids = _children(proc.pid)
        if sum("spawn_main" in cmd for cmd in kids.values()) >= n:
            return kids
        assert proc.poll() is None, "the run ended before its workers started"
        time.sleep(0.1)
    pytest.fail(f"{n} pool workers did not start within {timeout} s")


def _gone(pids, timeout: float = 10.0) -> set[int]:
    """The pids of `pids` still alive after up to `timeout` seconds."""
    deadline = time.monotonic() + timeout
    alive = set(pids)
    while alive and time.monotonic() < deadline:
        alive = {p for p in alive if _stat(p) is not None}
        time.sleep(0.1)
    return alive


def _kill_all(pids) -> None:
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except OSError:
            pass


def test_pool_workers_and_the_resource_tracker_die_with_a_killed_parent(tmp_path):
    # Issue 16 item 4: after kill -9 of run_cosim.py --workers 2 both workers (~525 MB each) and the
    # resource tracker lived on, finishing episodes whose results were lost.
    proc, _, _ = _start(tmp_path, "--workers", "2", "--episodes", "4", "--out", str(tmp_path / "r.jsonl"))
    kids = _workers_started(proc, 2)
    proc.kill()
    proc.wait(timeout=10)
    alive = _gone(kids)
    _kill_all(alive)  # do not leave them to the next test
    assert not alive, {p: kids[p] for p in alive}


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupted_pool_run_is_one_line_stops_its_workers_and_resumes(tmp_path, signum):
    # Issue 16 item 4: SIGINT printed a 26-line KeyboardInterrupt traceback; SIGTERM orphaned the pool.
    out = tmp_path / "r.jsonl"
    proc, _, stderr = _start(tmp_path, "--workers", "2", "--episodes", "4", "--out", str(out))
    kids = _workers_started(proc, 2)
    proc.send_signal(signum)
    rc = proc.wait(timeout=30)
    alive = _gone(kids)
    _kill_all(alive)
    err = stderr.read_text().strip()
    assert not alive, {p: kids[p] for p in alive}
    assert rc == 128 + signum and "Traceback" not in err, err
    last = err.splitlines()[-1]
    assert last.startswith("interrupted: ") and f"of 4 episodes done, records in {out}" in last, err


def test_a_second_run_on_the_same_results_file_waits_and_runs_nothing_twice(tmp_path, load_script):
    # Issue 16 item 6: two runs on one --out ran every episode twice (4 records for 2 keys).  The first
    # run here is this test holding the file's lock while it writes the records of both episodes.
    from cosim.runtime.results import EpisodeResult, read_results, results_lock

    out = tmp_path / "r.jsonl"
    args = ["--controller", "idm", "--max-steps", "50", "--episodes", "2", "--out", str(out)]
    run_cosim = load_script("run_cosim")
    _, tasks, _ = run_cosim.prepare(run_cosim.parse_args(args))
    with results_lock(out):
        proc, stdout, stderr = _start(tmp_path, "--episodes", "2", "--out", str(out))
        deadline = time.monotonic() + 90
        while "waiting for another run" not in stderr.read_text() and proc.poll() is None:
            assert time.monotonic() < deadline, "the second run never waited for the lock"
            time.sleep(0.1)
        for t in tasks:  # what the first run finishes while the second one waits
            r = EpisodeResult.from_key(t.key, outcome="timeout", success=False, collision="",
                                       collision_with="", off_road=False, steps=50, time_s=5.0,
                                       distance_m=1.0, mean_speed=0.2, cost_proximity=0.0, cost_lane=0.0,
                                       cost_offroad=0.0, ms_per_step=1.0, ms_controller=0.1,
                                       sumo_collisions=0, final_x=1.0)
            with open(out, "a") as fh:
                fh.write(r.to_json() + "\n")
    assert proc.wait(timeout=90) == 0, stderr.read_text()
    assert "waiting for another run" in stderr.read_text()
    assert " vehicle " not in stdout.read_text()  # it ran no episode
    records = read_results(out)
    assert len(records) == 2 and {r.key_id() for r in records} == {t.key.id() for t in tasks}
    assert all(json.loads(line)["max_steps"] == 50 for line in out.read_text().splitlines())
