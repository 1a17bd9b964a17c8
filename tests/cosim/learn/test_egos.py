"""The test-split ego list (cosim.learn.egos): written from a dataset, read without it, checked data."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import InputError
from cosim.learn.dataset_build import BuildConfig, build
from cosim.learn.egos import EgoList, SplitConfig, recomputed_split, test_egos_grid, write_test_egos
from ppuu.dataset_store import SPLITS

ROOT = Path(__file__).resolve().parents[3]
SLOT = "0500-0515"


@pytest.fixture(scope="module")
def ego_file(slot_dir, tmp_path_factory):
    """The test-ego list of the 1.5-minute fixture slot, its split recomputed from the recording (what a
    dataset build of it would hold; the slow test below checks that against a real build)."""
    out = tmp_path_factory.mktemp("egos") / "test-egos.json"
    doc = write_test_egos(None, out, data_dir=slot_dir, command="test", recompute=SplitConfig(slots=(SLOT,)))
    return out, doc


def test_the_list_holds_exactly_the_test_split_egos_the_cosimulation_can_run(ego_file, world):
    out, doc = ego_file
    episodes, split = recomputed_split(world, SplitConfig(slots=(SLOT,)))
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
    assert doc["sources"][SLOT]["sha256"] == world.slot_sha256(SLOT)
    assert ego_list.manifest_sha256 is None and doc["dataset"]["recomputed"]["split_seed"] == 0
    assert doc["written_by"] == "test" and doc["dataset"]["episodes"] == len(episodes)


@pytest.mark.slow
def test_a_datasets_list_equals_the_recomputed_one(ego_file, slot_dir, tmp_path):
    build(BuildConfig(slots=(SLOT,), out=tmp_path / "ds", data_dir=Path(slot_dir), store_frames=False,
                      progress=False))
    doc = write_test_egos(tmp_path / "ds", tmp_path / "d.json", data_dir=slot_dir, command="test")
    rec = ego_file[1]
    assert doc["egos"] == rec["egos"] and doc["skipped"] == rec["skipped"]
    assert doc["sources"] == rec["sources"] and doc["dataset"]["episodes"] == rec["dataset"]["episodes"]
    manifest = (tmp_path / "ds" / "manifest.json").read_bytes()
    assert doc["dataset"]["manifest_sha256"] == hashlib.sha256(manifest).hexdigest()
    assert doc["dataset"]["split"]["seed"] == 0
    split = np.load(tmp_path / "ds" / "split.npy")
    assert doc["dataset"]["test_episodes"] == int((split == SPLITS.index("test")).sum())


def test_select_spreads_evenly_and_deterministically(ego_file):
    ego_list = EgoList.load(ego_file[0])
    egos = ego_list.egos[SLOT]
    assert ego_list.select(SLOT, len(egos) + 5) == list(egos)
    two = ego_list.select(SLOT, 2)
    assert two == ego_list.select(SLOT, 2) and two[0] == egos[0] and two[-1] == egos[-1]
    with pytest.raises(InputError, match="not in the test-ego list"):
        ego_list.select("0400-0415", 1)


def test_grid_checks_the_data_is_the_lists(ego_file, slot_dir, tmp_path):
    data, chosen = test_egos_grid(1, None, ego_file[0], slot_dir)
    assert data == str(slot_dir) and list(chosen) == [SLOT] and len(chosen[SLOT]) == 1
    doc = json.loads(ego_file[0].read_text())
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
           str(ego_file[0]), "--data", str(slot_dir), "--episodes", "2", "--methods", "idm",
           "--traffic", "replay", "--max-steps", "5", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    got = [(r["vehicle_id"], r["start_frame"]) for r in map(json.loads, out.read_text().splitlines())]
    want = [(e.vehicle_id, e.start_frame) for e in EgoList.load(ego_file[0]).select(SLOT, 2)]
    assert got == want
    bad = subprocess.run(cmd[:-2] + ["--slots", "0400-0415", "--out", str(out)], capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "not in the test-ego list" in bad.stderr


def test_the_split_cache_is_made_in_a_cache_directory_that_does_not_exist_yet(world, tmp_path, monkeypatch):
    # A fresh machine has no cache directory: the first split_egos used to fail with FileNotFoundError.
    from cosim import record
    from cosim.learn.egos import _cached_split

    fresh = tmp_path / "new" / "cache"
    monkeypatch.setenv(record.CACHE_ENV, str(fresh))
    config = SplitConfig(slots=(SLOT,))
    table, codes = _cached_split(world, config, [world.slot_sha256(SLOT)])
    assert [p.name.startswith("split-") for p in fresh.iterdir()] == [True]
    want_table, want_codes = recomputed_split(world, config)
    assert np.array_equal(table, want_table) and np.array_equal(codes, want_codes)
    again = _cached_split(world, config, [world.slot_sha256(SLOT)])  # read back from the cache
    assert np.array_equal(again[0], table) and np.array_equal(again[1], codes)
