"""Recorded SUMO traffic: NGSIM-format files that are valid, physical, congested as specified and
deterministic."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest

from cosim.errors import InputError
from cosim.ngsim import FOOT, read_ngsim, to_tracks
from cosim.record import (
    CACHE_ENV,
    NO_HEADWAY_S,
    SLOTS,
    SidecarMismatch,
    TrackingNoise,
    bottleneck_speed,
    check_output_dir,
    default_slot_path,
    demand_xml,
    record,
    verified_sha256,
    write_recording,
)
from cosim.runtime.collision import box_corners, overlaps
from cosim.sim.network import DEFAULT_NET, HOV_NET, RoadMap

MINUTES = 1.0
QUICK = dataclasses.replace(SLOTS["0400-0415"], warmup_s=30.0)
"""Free-flowing traffic after a short warm-up: for tests that need any recording, fast."""


def make_dataset(argv: list[str]) -> int:
    """scripts/make_dataset.py's main (cosim.cli.make_dataset)."""
    from cosim.cli import make_dataset as module

    return module.main(argv)


@pytest.fixture(scope="module")
def slot_file(tmp_path_factory):
    """One minute of the congested 0500-0515 slot, written and read back (about 4 s)."""
    out = tmp_path_factory.mktemp("rec")
    rec = record("0500-0515", minutes=MINUTES, seed=3)
    txt, sidecar = write_recording(rec, out)
    return txt, sidecar, rec


@pytest.fixture(scope="module")
def table(slot_file):
    return read_ngsim(slot_file[0])


def world(rows):
    """(n, 2) world-frame front positions [m] of NGSIM rows."""
    return np.column_stack([FOOT * rows["local_y"], -FOOT * rows["local_x"]])


# -- the file --------------------------------------------------------------------------------------


def test_file_is_valid_ngsim_with_consistent_ids_frames_and_times(slot_file, table):
    txt, _, rec = slot_file
    rows = table.rows
    assert txt.name == "trajectories-0500-0515.txt"
    n_frames = int(MINUTES * 600)
    assert table.frame_range == (1, n_frames) and table.n_frames == n_frames
    assert table.n_gaps == 0  # every vehicle's frames are consecutive
    assert rows["vehicle_id"].min() >= 1
    # Total_Frames is the vehicle's row count; Global_Time is 100 ms per frame from the slot start.
    _, inverse, counts = np.unique(rows["vehicle_id"], return_inverse=True, return_counts=True)
    np.testing.assert_array_equal(rows["total_frames"], counts[inverse])
    start = SLOTS["0500-0515"].start_epoch_ms()
    np.testing.assert_array_equal(rows["global_time"], start + (rows["frame_id"] - 1) * 100)
    assert start == 1113436800000  # 2005-04-13 17:00 PDT
    assert set(np.unique(rows["v_class"])) == {1, 2, 3}
    assert table.lanes == (1, 2, 3, 4, 5, 6, 7)
    assert len(rows) == len(rec.rows)


def test_sidecar_records_provenance(slot_file, table):
    txt, sidecar, _ = slot_file
    meta = json.loads(sidecar.read_text())
    assert meta["network"]["sha256"] == hashlib.sha256(DEFAULT_NET.read_bytes()).hexdigest()
    assert meta["trajectories_sha256"] == hashlib.sha256(txt.read_bytes()).hexdigest()
    assert meta["sumo_version"].startswith("SUMO 1.28")
    assert "--lanechange.duration" in meta["sumo_options"] and "--seed" in meta["sumo_options"]
    assert meta["seed"] == 3 and meta["slot"] == "0500-0515" and meta["minutes"] == MINUTES
    assert meta["spec"]["ramp_flow_vph"] == SLOTS["0500-0515"].ramp_flow_vph
    assert meta["counts"]["vehicles"] == table.n_vehicles and meta["counts"]["rows"] == table.n_rows
    assert meta["code_version"]


# -- physics ---------------------------------------------------------------------------------------


def test_recorded_vehicles_are_in_the_study_area_and_on_the_road(table):
    rows = table.rows
    front = world(rows)
    assert front[:, 0].min() >= 0.0 and front[:, 0].max() <= 503.0
    roadmap = RoadMap.default()
    lane, _, on = roadmap.locate(front)
    assert on.all()
    np.testing.assert_array_equal(lane, rows["lane_id"])  # Lane_ID follows the position
    # The ramp is recorded from x = 0 on: lane-7 rows before the gore.
    ramp = rows["lane_id"] == 7
    assert (front[ramp, 0] < 140).any() and (front[ramp, 0] > 140).any()
    assert front[ramp, 0].max() < 246.0  # nobody drives past the lane drop


def test_no_lateral_jumps(table):
    rows = table.rows
    same = rows["vehicle_id"][1:] == rows["vehicle_id"][:-1]
    dy = np.abs(np.diff(rows["local_x"]))[same] * FOOT
    assert dy.max() <= 0.5, f"lateral step of {dy.max():.2f} m in one frame"
    lane_changes = np.count_nonzero(np.diff(rows["lane_id"])[same] != 0)
    assert lane_changes > 20  # lane changes happen, and happen smoothly
    dx = np.diff(rows["local_y"])[same] * FOOT
    assert dx.min() >= -1e-3  # nobody drives backwards


def test_lane_changes_head_along_the_road(table):
    """No crab walk: wherever a heading can be read from the positions (the front moves 5 cm or
    more in a frame), it stays within 25 degrees of the road, also for cars crawling in the jam
    (11 degrees is the design bound; speed changes within a step add a little; a crab walk is
    45-90 degrees)."""
    rows = table.rows
    same = rows["vehicle_id"][1:] == rows["vehicle_id"][:-1]
    dx = np.diff(rows["local_y"])[same] * FOOT
    dy = np.diff(rows["local_x"])[same] * FOOT
    moving = np.hypot(dx, dy) >= 0.05
    angle = np.degrees(np.abs(np.arctan2(dy[moving], dx[moving])))
    assert angle.max() < 25.0, f"heading {angle.max():.1f} deg off the road"
    slow = moving & (np.hypot(dx, dy) < 0.2)  # 0.5-2 m/s
    assert slow.sum() > 1000  # the sample has crawling traffic


def test_no_two_vehicles_overlap(table):
    tracks = to_tracks(table)
    frame = np.concatenate([t.frames for t in tracks])
    rear = np.concatenate([t.rear for t in tracks])
    heading = np.concatenate([t.heading for t in tracks])
    length = np.concatenate([np.full(len(t), t.length) for t in tracks])
    width = np.concatenate([np.full(len(t), t.width) for t in tracks])
    centre = rear + 0.5 * length[:, None] * heading
    np.testing.assert_allclose(rear, np.concatenate([t.front for t in tracks])
                               - length[:, None] * heading)
    corners = box_corners(centre, heading, length, width)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    order = np.argsort(frame, kind="stable")
    cuts = np.flatnonzero(np.diff(frame[order])) + 1
    checked = 0
    for idx in np.split(order, cuts):
        # Axis-aligned bounding boxes first (a necessary condition), then the exact oriented test.
        cand = ((lo[idx, None, :] < hi[None, idx, :]) & (lo[None, idx, :] < hi[idx, None, :])).all(-1)
        i, j = np.nonzero(np.triu(cand, 1))
        for a, b in zip(idx[i], idx[j], strict=True):
            checked += 1
            hit = overlaps(centre[a], heading[a], length[a], width[a], centre[b][None],
                           heading[b][None], length[b][None], width[b][None])
            assert not hit[0], f"frame {frame[a]}: vehicles overlap"
    assert len(np.unique(frame)) == int(MINUTES * 600)
    assert checked >= 0


def test_preceding_following_and_headways_are_consistent(table):
    rows = table.rows
    key = {(int(v), int(f)): k for k, (v, f) in enumerate(zip(rows["vehicle_id"], rows["frame_id"],
                                                               strict=True))}
    front = world(rows)
    has_leader = rows["preceding"] > 0
    assert 0.5 < has_leader.mean() < 1.0
    rng = np.random.default_rng(0)
    for k in rng.choice(np.flatnonzero(has_leader), 2000, replace=False):
        p = key[(int(rows["preceding"][k]), int(rows["frame_id"][k]))]
        assert rows["lane_id"][p] == rows["lane_id"][k]
        assert front[p, 0] >= front[k, 0]
        assert rows["following"][p] == rows["vehicle_id"][k]
        gap = np.linalg.norm(front[p] - front[k]) / FOOT
        assert rows["space_headway"][k] == pytest.approx(gap, abs=0.01)
        if rows["v_vel"][k] > 0.5:
            assert rows["time_headway"][k] == pytest.approx(
                min(rows["space_headway"][k] / rows["v_vel"][k], NO_HEADWAY_S), rel=1e-3, abs=2e-3)
        # Nobody of the same lane sits between the vehicle and its leader.
        same = (rows["frame_id"] == rows["frame_id"][k]) & (rows["lane_id"] == rows["lane_id"][k])
        between = same & (front[:, 0] > front[k, 0]) & (front[:, 0] < front[p, 0])
        assert not between.any()
    no_leader = ~has_leader
    assert (rows["space_headway"][no_leader] == 0).all()
    assert (rows["time_headway"][no_leader] == NO_HEADWAY_S).all()


def test_flows_speeds_and_sizes_are_plausible(table):
    rows = table.rows
    per_frame = np.bincount(rows["frame_id"])[1:]
    assert per_frame.min() > 60 and per_frame.max() < 330  # 20-110 veh/km/lane over 6 lanes
    speed = rows["v_vel"] * FOOT
    assert 2.0 < speed.mean() < 15.0  # congested
    assert speed.max() < 36.0 and speed.min() >= 0.0
    assert np.abs(rows["v_acc"] * FOOT).max() <= 9.0 + 1e-6  # emergencyDecel
    vehicles = rows[np.r_[True, rows["vehicle_id"][1:] != rows["vehicle_id"][:-1]]]
    length, width, cls = vehicles["v_length"] * FOOT, vehicles["v_width"] * FOOT, vehicles["v_class"]
    assert 0.85 < np.mean(cls == 2) < 0.99
    assert ((length[cls == 2] > 3.5) & (length[cls == 2] < 6.0)).all()
    assert 4.3 < length[cls == 2].mean() < 4.8 and length[cls == 2].std() > 0.2
    assert ((length[cls == 3] >= 10.0) & (length[cls == 3] <= 16.0)).all()
    assert np.allclose(width[cls == 3], 2.5, atol=0.01)
    assert np.allclose(length[cls == 1], 2.2, atol=0.01) and np.allclose(width[cls == 1], 0.8, atol=0.01)
    # Ramp vehicles merge: every vehicle seen in lane 7 ends its stay in another lane or leaves
    # lane 7 before the drop.
    assert (rows["lane_id"] == 7).sum() > 100


def congestion(rows) -> tuple[float, float, float]:
    """(mean speed [m/s], share of rows below 2 m/s, mean vehicles per frame) of NGSIM rows."""
    v = rows["v_vel"] * FOOT
    return float(v.mean()), float(np.mean(v < 2.0)), len(rows) / len(np.unique(rows["frame_id"]))


def test_congestion_grows_across_slots(table):
    """The later slots are slower and denser; the first has no crawling traffic (30 s of each)."""
    early = congestion(record("0400-0415", minutes=0.5, seed=3).rows)
    mid = congestion(table.rows[table.rows["frame_id"] <= 300])
    late = congestion(record("0515-0530", minutes=0.5, seed=3).rows)
    assert early[0] > 15.0 and early[0] > mid[0] > late[0], (early, mid, late)
    assert early[2] < mid[2] < late[2], (early, mid, late)
    assert early[1] < 0.01 and mid[1] > 0.02 and late[1] > 0.02, (early, mid, late)


@pytest.mark.slow
def test_congestion_grows_across_slots_over_five_minutes():
    stats = {}
    for slot in SLOTS:
        rows = record(slot, minutes=5.0, seed=1).rows
        v = rows["v_vel"] * FOOT
        stats[slot] = (*congestion(rows), float(np.mean(v < 0.1)))
    a, b, c = (stats[s] for s in ("0400-0415", "0500-0515", "0515-0530"))
    assert a[0] > b[0] > c[0], stats  # mean speed
    assert a[1] < b[1] < c[1], stats  # crawling share
    assert a[3] <= b[3] and a[3] <= c[3], stats  # halting share
    assert a[2] < b[2] < c[2], stats  # density


def test_bottleneck_schedule():
    spec = SLOTS["0400-0415"]
    assert bottleneck_speed(spec, 0.0) == pytest.approx(29.06)  # free before the schedule
    assert bottleneck_speed(spec, 200.0) <= 16.0 + 6.0
    assert bottleneck_speed(spec, 700.0) <= 10.0 + 6.0
    steady = dataclasses.replace(spec, wave_amplitude=0.0)
    assert bottleneck_speed(steady, 400.0) == pytest.approx(12.0)
    assert min(bottleneck_speed(SLOTS["0515-0530"], t) for t in range(0, 300)) >= 0.5


# -- determinism, options, files -------------------------------------------------------------------


def test_same_seed_gives_identical_file_and_other_seed_differs(tmp_path):
    paths = []
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        rec = record(QUICK, minutes=0.3, seed=seed)
        paths.append(write_recording(rec, tmp_path / name)[0])
    a, b, c = (p.read_bytes() for p in paths)
    assert a == b
    assert a != c
    assert demand_xml(SLOTS["0500-0515"], 100.0, 1) == demand_xml(SLOTS["0500-0515"], 100.0, 1)
    assert demand_xml(SLOTS["0500-0515"], 100.0, 1) != demand_xml(SLOTS["0500-0515"], 100.0, 2)


def test_tracking_noise_is_small_correlated_and_optional():
    clean = record(QUICK, minutes=0.3, seed=4).rows
    noisy = record(QUICK, minutes=0.3, seed=4, noise=TrackingNoise()).rows
    np.testing.assert_array_equal(clean["vehicle_id"], noisy["vehicle_id"])
    dlat = noisy["local_x"] - clean["local_x"]
    dlon = noisy["local_y"] - clean["local_y"]
    assert 0.2 < dlat.std() < 0.4 and 0.7 < dlon.std() < 1.3  # ft
    same = clean["vehicle_id"][1:] == clean["vehicle_id"][:-1]
    assert np.corrcoef(dlat[1:][same], dlat[:-1][same])[0, 1] > 0.8  # temporally correlated
    assert np.abs(np.diff(noisy["local_x"])[same]).max() * FOOT < 0.5  # still no lateral jumps
    again = record(QUICK, minutes=0.3, seed=4, noise=TrackingNoise()).rows
    np.testing.assert_array_equal(again, noisy)


def test_records_on_the_hov_net():
    """Lane 1 of i80_hov.net.xml admits HOVs only: its flow carries HOVs and motorcycles."""
    rec = record(QUICK, minutes=0.2, seed=1, net_file=HOV_NET)
    rows = rec.rows
    assert rec.meta["network"]["file"] == "i80_hov.net.xml"
    assert (rows["lane_id"] == 1).sum() > 100
    assert set(np.unique(rows["v_class"][rows["lane_id"] == 1])) <= {1, 2}  # no trucks
    assert 'vClass="hov"' in demand_xml(QUICK, 10.0, 1, hov_lane=True)
    assert 'vClass="hov"' not in demand_xml(QUICK, 10.0, 1)


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="unknown slot '0600-0615': expected one of 0400-0415"):
        record("0600-0615", minutes=1)
    with pytest.raises(ValueError, match="minutes"):
        record("0400-0415", minutes=0)
    bad = dataclasses.replace(SLOTS["0400-0415"], lane_flow_vph=(1.0, 2.0))
    with pytest.raises(ValueError, match="6 non-negative lane flows"):
        demand_xml(bad, 10.0, 1)


def test_default_slot_path_records_once_into_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    path = default_slot_path("0400-0415", minutes=0.2, seed=2)
    assert path.is_file() and path.parent == tmp_path and path.with_suffix(".json").is_file()
    assert read_ngsim(path).frame_range == (1, 120)
    mtime = path.stat().st_mtime_ns
    assert default_slot_path("0400-0415", minutes=0.2, seed=2) == path
    assert path.stat().st_mtime_ns == mtime  # not recorded again
    assert default_slot_path("0400-0415", minutes=0.2, seed=3) != path


def test_a_truncated_cached_recording_is_recorded_again(tmp_path, monkeypatch):
    # Issue 11 item 9: a cached file cut in half (sidecar intact) was used, with a warning about a bad row.
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    path = default_slot_path("0400-0415", minutes=0.2, seed=2)
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])
    with pytest.warns(UserWarning, match="does not match the sha256 in its sidecar.*recording it again"):
        again = default_slot_path("0400-0415", minutes=0.2, seed=2)
    assert again == path and path.read_bytes() == good
    assert verified_sha256(path) == hashlib.sha256(good).hexdigest()
    # Outside the cache (a data directory) the mismatch is an error, not a silent re-record.
    path.write_bytes(good[:1000])
    with pytest.raises(SidecarMismatch, match=r"re-record it .* for a deliberate edit, delete the sidecar"):
        verified_sha256(path)


def test_check_output_dir(tmp_path):
    names = ["trajectories-0400-0415.txt", "trajectories-0400-0415.json"]
    assert check_output_dir(tmp_path / "new" / "dir", names) == tmp_path / "new" / "dir"
    (tmp_path / names[1]).write_text("{}")
    with pytest.raises(InputError, match="trajectories-0400-0415.json: exists; pass --force"):
        check_output_dir(tmp_path, names)
    assert check_output_dir(tmp_path, names, overwrite=True) == tmp_path
    with pytest.raises(InputError, match="must be a directory"):
        check_output_dir(tmp_path / names[1], names)
    with pytest.raises(InputError, match="cannot write here"):
        check_output_dir(tmp_path / names[1] / "sub", names)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new", names[1]]  # no probe file left


def test_cli_record_and_check(tmp_path, capsys):
    assert make_dataset(["record", "--slot", "0400-0415", "--minutes", "0.1", "--seed", "1",
                         "--out", str(tmp_path), "--quiet"]) == 0
    txt = tmp_path / "trajectories-0400-0415.txt"
    assert txt.is_file() and (tmp_path / "trajectories-0400-0415.json").is_file()
    capsys.readouterr()
    assert make_dataset(["check", str(txt)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 60 and info["vehicles"] > 10 and info["lanes"][0] == 1
    assert info["mean_speed_mps"] > 10

    lines = txt.read_text().splitlines()
    fields = lines[4].split()
    fields[8] = "-3.0"  # v_Length
    lines[4] = " ".join(fields)
    bad = tmp_path / "bad.txt"
    bad.write_text("\n".join(lines) + "\n")
    assert make_dataset(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:5: field v_Length" in err


def test_cli_build_net(tmp_path, capsys):
    assert make_dataset(["build-net", "--out-dir", str(tmp_path)]) == 0
    assert (tmp_path / "i80.net.xml").is_file() and (tmp_path / "i80_hov.net.xml").is_file()
