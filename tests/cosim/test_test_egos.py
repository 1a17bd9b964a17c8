"""The test-split ego list (cosim.test_egos): written from a dataset, read without it, checked data."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.dataset_build import BuildConfig, build
from cosim.errors import InputError
from cosim.test_egos import EgoList, test_egos_grid, write_test_egos
from ppuu.dataset import SPLITS

ROOT = Path(__file__).resolve().parents[2]
SLOT = "0500-0515"
MAX_VEHICLES = 120
"""Episodes of the first 120 vehicles (a quick build; about a dozen test episodes)."""


@pytest.fixture(scope="module")
def ego_file(slot_dir, tmp_path_factory):
    """A dataset of the 1.5-minute test slot (boxes only) and its test-ego list."""
    tmp = tmp_path_factory.mktemp("egos")
    build(BuildConfig(slots=(SLOT,), out=tmp / "ds", data_dir=Path(slot_dir), store_frames=False,
                      max_vehicles=MAX_VEHICLES, progress=False))
    out = tmp / "test-egos.json"
    doc = write_test_egos(tmp / "ds", out, data_dir=slot_dir, command="test")
    return tmp / "ds", out, doc


def test_the_list_holds_exactly_the_test_split_egos_the_cosimulation_can_run(ego_file, world):
    ds, out, doc = ego_file
    episodes = np.load(ds / "episodes.npy")
    split = np.load(ds / "split.npy")
    test_ids = {int(v) for v in episodes[split == SPLITS.index("test"), 1]}
    other_ids = {int(v) for v in episodes[split != SPLITS.index("test"), 1]}
    eligible = set(world.episode_vehicles(SLOT).tolist())
    ego_list = EgoList.load(out)
    listed = [e.vehicle_id for e in ego_list.egos[SLOT]]
    assert len(listed) >= 2, "the fixture slot should have runnable test egos"
    assert set(listed) == test_ids & eligible and not set(listed) & other_ids
    assert doc["skipped"][SLOT] == len(test_ids - eligible)
    log = world.log(SLOT)
    starts = [e.start_frame for e in ego_list.egos[SLOT]]
    assert starts == [int(log.track(v).frames[0]) for v in listed] == sorted(starts)
    import hashlib

    assert ego_list.manifest_sha256 == hashlib.sha256((ds / "manifest.json").read_bytes()).hexdigest()
    assert doc["sources"][SLOT]["sha256"] == world.slot_sha256(SLOT)
    assert doc["dataset"]["split"]["seed"] == 0 and doc["written_by"] == "test"


def test_select_spreads_evenly_and_deterministically(ego_file):
    ego_list = EgoList.load(ego_file[1])
    egos = ego_list.egos[SLOT]
    assert ego_list.select(SLOT, len(egos) + 5) == list(egos)
    two = ego_list.select(SLOT, 2)
    assert two == ego_list.select(SLOT, 2) and two[0] == egos[0] and two[-1] == egos[-1]
    with pytest.raises(InputError, match="not in the test-ego list"):
        ego_list.select("0400-0415", 1)


def test_grid_checks_the_data_is_the_lists(ego_file, slot_dir, tmp_path):
    data, chosen = test_egos_grid(1, None, ego_file[1], slot_dir)
    assert data == str(slot_dir) and list(chosen) == [SLOT] and len(chosen[SLOT]) == 1
    doc = json.loads(ego_file[1].read_text())
    doc["sources"][SLOT]["sha256"] = "0" * 64
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="not the ones") as exc:
        test_egos_grid(1, None, bad, slot_dir)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("text,match", [(None, "no such file"), ("{", "unreadable"),
                                        ('{"format": "x"}', "not a test-ego list")])
def test_bad_list_is_one_line(tmp_path, text, match):
    path = tmp_path / "l.json"
    if text is not None:
        path.write_text(text)
    with pytest.raises(InputError, match=match):
        EgoList.load(path)


def test_evaluate_runs_the_lists_egos(ego_file, slot_dir, tmp_path):
    out = tmp_path / "r.jsonl"
    cmd = [sys.executable, str(ROOT / "scripts" / "evaluate.py"), "--egos", "test", "--egos-file",
           str(ego_file[1]), "--data", str(slot_dir), "--episodes", "2", "--methods", "idm",
           "--traffic", "replay", "--max-steps", "5", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    got = [(r["vehicle_id"], r["start_frame"]) for r in map(json.loads, out.read_text().splitlines())]
    want = [(e.vehicle_id, e.start_frame) for e in EgoList.load(ego_file[1]).select(SLOT, 2)]
    assert got == want
    bad = subprocess.run(cmd[:-2] + ["--slots", "0400-0415", "--out", str(out)], capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "not in the test-ego list" in bad.stderr
