"""The episode builder: states and actions consistent with the kinematic model and with the co-simulation's
logged ego, frames and costs as the co-simulation renders them, provenance, the split, and bad input."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cosim.learn.dataset_build import BuildConfig, add_drift, build, split_codes
from cosim.learn.log_episodes import VALID_X, clip_states, longest_run, track_speeds
from cosim.sim.ego import log_states
from ppuu import kinematics
from ppuu.dataset import open_dataset

SLOT = "0500-0515"
MAX_VEHICLES = 40


@pytest.fixture(scope="module")
def built(slot_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("episodes") / "ds"
    manifest = build(BuildConfig(slots=(SLOT,), out=out, data_dir=Path(slot_dir), max_vehicles=MAX_VEHICLES,
                                 progress=False, store_frames=True))
    return out, manifest


def test_actions_reproduce_the_states_through_the_kinematic_model(built):
    ds = open_dataset(built[0])
    states, actions = np.asarray(ds.states), np.asarray(ds.actions)
    for _, _, _, n, off in np.asarray(ds.episodes):
        s, a = states[off:off + n], actions[off:off + n]
        assert np.isnan(a[-1]).all()  # no next state
        assert not np.isnan(a[:-1]).any()
        np.testing.assert_allclose(kinematics.step(s[:-1], a[:-1]), s[1:], rtol=0, atol=1e-9)
    real = actions[~np.isnan(actions).any(1)]
    assert np.abs(real[:, 0]).max() <= kinematics.ACCEL_BOUND + 1e-9
    assert np.abs(real[:, 1]).max() <= kinematics.TURN_BOUND + 1e-9


def test_states_are_the_cosimulations_logged_ego_states_inside_the_study_area(built, world):
    ds = open_dataset(built[0])
    log = world.log(SLOT)
    unclipped = 0
    for e in range(len(ds)):
        info = ds.episode(e)
        track = log.track(info["vehicle_id"])
        lo = int(info["first_frame"] - track.frames[0])
        stored = np.asarray(ds.states[info["offset"]:info["offset"] + info["frames"]])
        ref, clipped = clip_states(log_states(track.rear, track.heading))
        np.testing.assert_array_equal(stored, ref[lo:lo + info["frames"]])
        if not clipped.any():
            unclipped += 1
            plain = log_states(track.rear, track.heading)
            np.testing.assert_array_equal(stored, plain[lo:lo + info["frames"]])
        centre_x = stored[:, 0] + 0.5 * info["length"] * stored[:, 2]
        assert centre_x.min() >= VALID_X[0] and centre_x.max() <= VALID_X[1]
        assert info["frames"] >= built[1]["counts"]["min_frames"]
        assert info["length"] == pytest.approx(track.length, abs=1e-5)
    assert unclipped > 0


def test_drift_is_the_distance_from_the_logged_positions_and_add_drift_recomputes_it(built, world, tmp_path):
    out, manifest = built
    ds = open_dataset(out)
    log = world.log(SLOT)
    for e in range(len(ds)):
        info = ds.episode(e)
        track = log.track(info["vehicle_id"])
        lo = int(info["first_frame"] - track.frames[0])
        rows = slice(info["offset"], info["offset"] + info["frames"])
        expect = np.hypot(*(np.asarray(ds.states[rows])[:, :2] - track.rear[lo:lo + info["frames"]]).T)
        np.testing.assert_allclose(np.asarray(ds.drift[rows]), expect, rtol=1e-6, atol=1e-6)
    assert manifest["drift"]["max_m"] == pytest.approx(float(np.asarray(ds.drift).max()), abs=1e-3)
    # A dataset built without drift.npy gets the same array from add_drift.
    copy = tmp_path / "old"
    shutil.copytree(out, copy)
    (copy / "drift.npy").unlink()
    summary = add_drift(copy)
    np.testing.assert_array_equal(np.load(copy / "drift.npy"), np.asarray(ds.drift))
    assert summary["frames_above"] == manifest["drift"]["frames_above"]
    assert json.loads((copy / "manifest.json").read_text())["files"]["drift.npy"]["shape"] == [ds.n_frames]


def test_frames_and_costs_match_the_cosimulation_renderer(built, world):
    ds = open_dataset(built[0])
    log = world.log(SLOT)
    rng = np.random.default_rng(0)
    rows = rng.integers(0, ds.n_frames, 40)
    eps = np.searchsorted(np.asarray(ds.episodes[:, 4]), rows, side="right") - 1
    for r, e in zip(rows, eps, strict=True):
        info = ds.episode(int(e))
        frame = info["first_frame"] + (r - info["offset"])
        sl = log.at(frame)
        keep = sl.vehicle_id != info["vehicle_id"]
        centre = sl.front[keep] - 0.5 * sl.length[keep, None] * sl.heading[keep]
        boxes = np.column_stack([centre, sl.heading[keep], sl.length[keep], sl.width[keep]])
        s = np.asarray(ds.states[r])
        ref = world.renderer.rasteriser.render_single(s[:2] + 0.5 * info["length"] * s[2:4], s[2:4],
                                                      info["length"], info["width"], boxes)
        stored = np.asarray(ds.frames[r])
        assert np.abs(ref[:3].astype(int) - stored.astype(int)).max() <= 1
        np.testing.assert_array_equal(ref[3], np.asarray(ds.ego[e]))
        costs = world.step_costs(np.concatenate([stored, ref[3:]])[None], info["length"], info["width"],
                                 np.array([s[4]]))
        np.testing.assert_allclose(np.asarray(ds.costs[r]),
                                   [costs["proximity"][0], costs["lane"][0], costs["offroad"][0]], atol=1e-6)
    # Some frames show traffic close enough to cost something.
    assert float(np.asarray(ds.costs[:, 0]).max()) > 0.1


def test_manifest_provenance_counts_and_split(built, slot_dir):
    out, manifest = built
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk == manifest
    src = manifest["sources"][0]
    data = (Path(slot_dir) / f"trajectories-{SLOT}.txt").read_bytes()
    assert src["sha256"] == hashlib.sha256(data).hexdigest()
    assert manifest["code_version"]
    c = manifest["counts"]
    assert c["vehicles"] == MAX_VEHICLES
    assert c["episodes"] + c["skipped_short"] + c["skipped_no_valid_frames"] == c["vehicles"]
    assert c["skipped_short"] + c["skipped_no_valid_frames"] > 0  # the area's first vehicles are cut off
    ds = open_dataset(out)
    assert len(ds) == c["episodes"] and ds.n_frames == c["frames"]
    assert c["actions"] == c["frames"] - c["episodes"]
    per = c["per_split"]
    assert sum(v["episodes"] for v in per.values()) == c["episodes"]
    assert per["train"]["episodes"] == int(0.8 * c["episodes"])
    assert per["val"]["episodes"] == int(0.1 * c["episodes"])
    for name, info in manifest["files"].items():
        assert (out / name).stat().st_size == info["bytes"]
    assert not any(p.name.endswith((".pkl", ".pickle", ".pth", ".pt")) for p in out.iterdir())


def test_split_is_a_seeded_disjoint_partition():
    a = split_codes(101, seed=0)
    np.testing.assert_array_equal(a, split_codes(101, seed=0))
    assert not np.array_equal(a, split_codes(101, seed=1))
    assert np.bincount(a).tolist() == [80, 10, 11]


def test_speed_steps_beyond_the_bound_are_clipped_and_tracked():
    v = np.array([10.0, 10.0, 12.0, 12.0, 12.0, 12.0])  # one +20 m/s^2 step
    out, clipped = track_speeds(v)
    assert clipped.tolist() == [False, True, True, True, False]
    np.testing.assert_allclose(np.diff(out)[:4], [0.0, 0.617, 0.617, 0.617])
    assert out[-1] == pytest.approx(10.0 + 3 * 0.617 + 0.149, abs=1e-9)
    same, none = track_speeds(np.array([1.0, 1.2, 1.1]))
    assert not none.any() and same.tolist() == [1.0, 1.2, 1.1]
    # Positions follow the clipped speeds.
    states = np.zeros((6, 5))
    states[:, 2] = 1.0
    states[:, 4] = v
    states[:, 0] = np.r_[0, np.cumsum(v[:-1] * 0.1)]
    fixed, _ = clip_states(states)
    acts = kinematics.inverse(torch.from_numpy(fixed)).numpy()
    np.testing.assert_allclose(kinematics.step(fixed[:-1], acts), fixed[1:], atol=1e-12)
    assert np.abs(acts[:, 0]).max() <= kinematics.ACCEL_BOUND + 1e-9


def test_longest_run():
    assert longest_run(np.array([True, False, True, True, False, True])) == (2, 4)
    assert longest_run(np.zeros(3, dtype=bool)) == (0, 0)
    assert longest_run(np.ones(3, dtype=bool)) == (0, 3)


def _make_dataset_main(argv):
    from cosim.cli import make_dataset

    return make_dataset.main(argv)


@pytest.mark.parametrize("case", ["malformed", "missing", "unknown_slot", "existing"])
def test_bad_input_is_one_line_and_exit_2(case, tmp_path, capsys, built):
    data = tmp_path / "data"
    data.mkdir()
    out = tmp_path / "out"
    slots = SLOT
    if case == "malformed":
        (data / f"trajectories-{SLOT}.txt").write_text("1 1 2 3\nnot a number at all\n")
    elif case == "unknown_slot":
        data = None
        slots = "0600-0615"
    elif case == "existing":
        out = built[0]
    argv = ["episodes", "--slots", slots, "--out", str(out), "--quiet"] + ([] if data is None else
                                                                         ["--data", str(data)])
    assert _make_dataset_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    expect = {"malformed": f"trajectories-{SLOT}.txt:1", "missing": "no trajectories file",
              "unknown_slot": "0600-0615", "existing": "already holds a dataset"}[case]
    assert expect in err
    if case != "existing":
        assert not out.exists()
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.partial")]


def test_cli_builds_and_reports(slot_dir, tmp_path, capsys):
    out = tmp_path / "ds"
    # The CLI has no --max-vehicles; a 400-frame minimum on the short recording keeps it quick.
    rc = _make_dataset_main(["episodes", "--slots", SLOT, "--data", str(slot_dir), "--out", str(out),
                             "--quiet", "--min-frames", "400"])
    assert rc == 0
    line = capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert f"{manifest['counts']['episodes']} episodes" in line
    # Boxes only by default: nothing rendered, so neither frames nor costs are stored.
    assert not (out / "frames.npy").exists() and not manifest["frames_stored"]
    assert not (out / "costs.npy").exists() and manifest["timings_s"]["render_and_costs"] < 1.0
    assert math.isfinite(manifest["normaliser"]["state_std"][4])


def test_a_killed_builds_partial_directory_is_removed_by_the_next_build(slot_dir, tmp_path, capsys):
    # A killed `make-dataset episodes` left its hidden .OUT.partial-* directory (GBs for a frames build).
    import subprocess

    from cosim.learn.dataset_build import OWNER_FILE, remove_stale_partials

    out = tmp_path / "ds"
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    stale = tmp_path / ".ds.partial-dead"
    stale.mkdir()
    (stale / OWNER_FILE).write_text(f"{gone.pid}\n")
    (stale / "frames.npy").write_bytes(b"x" * 10)
    old = tmp_path / ".ds.partial-old"  # left by a build from before the owner file
    old.mkdir()
    live = tmp_path / ".ds.partial-live"
    live.mkdir()
    (live / OWNER_FILE).write_text(f"{os.getpid()}\n")
    other = tmp_path / ".other.partial-x"  # another dataset's
    other.mkdir()
    assert remove_stale_partials(out) == [stale, old]
    assert live.exists() and other.exists() and "removed" in capsys.readouterr().err
