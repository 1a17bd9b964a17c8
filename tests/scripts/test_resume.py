"""A batch killed mid-run resumes without redoing or losing finished episodes (DESIGN.md §9)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _records(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out


def test_killed_batch_resumes(slot_dir, tmp_path):
    out = tmp_path / "r.jsonl"
    cmd = [sys.executable, str(ROOT / "scripts" / "run_cosim.py"), "--data", str(slot_dir), "--episodes", "4",
           "--controller", "idm", "--traffic", "sumo", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while len(_records(out)) < 1 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    done = _records(out)
    assert 1 <= len(done) < 4, "the kill should land mid-batch"
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    final = _records(out)
    keys = [(r["vehicle_id"], r["seed"], r["controller"]) for r in final]
    assert len(final) == 4 and len(set(keys)) == 4  # nothing lost, nothing run twice
    assert final[: len(done)] == done  # finished records untouched
    # The rerun only ran what was missing: it printed one line per new episode.
    assert rerun.stdout.count("  vehicle ") == 4 - len(done)
