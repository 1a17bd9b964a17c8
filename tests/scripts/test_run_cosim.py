"""The main job from the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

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


@pytest.mark.slow  # ~15 s idle, a minute on a loaded machine (a policy, SUMO, matplotlib in a subprocess)
def test_video_of_an_episode_with_learned_traffic(slot_dir, tmp_path):
    """--video with policy-driven traffic: a GIF whose frames mark the learned cars (purple); a bad
    --video-every is refused before anything runs."""
    import imageio.v2 as imageio
    import numpy as np

    from cosim.eval.video_captions import CONTROLLER_COLOURS

    gif = tmp_path / "ep.gif"
    base = [sys.executable, str(ROOT / "scripts" / "run_cosim.py"), "--data", str(slot_dir),
            "--episodes", "1", "--controller", "idm", "--traffic", "replay:0.5,cfm-km-pl:0.5",
            "--max-steps", "5"]
    proc = subprocess.run(base + ["--video", str(gif), "--video-every", "5"], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    frames = imageio.mimread(gif)
    assert len(frames) == 5  # 20 context steps + 5 controlled, every 5th
    last = np.asarray(frames[-1])[..., :3]
    purple = np.all(last == np.array(CONTROLLER_COLOURS["policy"], np.uint8), axis=-1)
    assert purple.sum() > 50  # policy-driven cars (and the legend's patch)
    bad = subprocess.run(base + ["--video", str(tmp_path / "x.gif"), "--video-every", "0"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--video-every" in bad.stderr and not (tmp_path / "x.gif").exists()
