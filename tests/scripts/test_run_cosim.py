"""The main job from the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_run_cosim_writes_one_record_per_episode(slot_dir, tmp_path):
    out = tmp_path / "r.jsonl"
    cmd = [sys.executable, str(ROOT / "scripts" / "run_cosim.py"), "--data", str(slot_dir), "--episodes", "2",
           "--controller", "expert", "--traffic", "replay", "--out", str(out), "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(records) == 2 and all(r["outcome"] == "success" for r in records)
    assert "summary: 2 episodes | success 100.0%" in proc.stdout


def test_stress_scenario_reports_pass_or_fail(tmp_path):
    cmd = [sys.executable, str(ROOT / "scripts" / "run_cosim.py"), "--scenario", "stress",
           "--controller", "keep-lane", "--stress-decel", "8"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "FAIL" in proc.stdout and "passed 0/1" in proc.stdout
