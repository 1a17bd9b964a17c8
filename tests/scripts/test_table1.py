"""scripts/table1.py: the grid and its seed pairing, resume, the table and plot, bad input."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from cosim.cli import table1  # scripts/table1.py runs it
from cosim.learn.egos import FORMAT, VERSION
from cosim.runtime.results import EpisodeKey, EpisodeResult
from cosim.runtime.specs import file_hash
from ppuu.models.policy import ASSETS

ROOT = Path(__file__).resolve().parents[2]
SLOT = "0500-0515"




@pytest.fixture(scope="module")
def ego_list(world, tmp_path_factory):
    """A test-ego list of three episode vehicles of the fixture slot (no dataset needed)."""
    log = world.log(SLOT)
    ids = world.episode_vehicles(SLOT)[:3]
    doc = {"format": FORMAT, "version": VERSION, "dataset": {"manifest_sha256": "f" * 64},
           "sources": {SLOT: {"sha256": world.slot_sha256(SLOT), "minutes": None, "seed": None}},
           "egos": {SLOT: [[int(v), int(log.track(v).frames[0])] for v in ids]}}
    path = tmp_path_factory.mktemp("egos") / "egos.json"
    path.write_text(json.dumps(doc))
    return path


def test_grid_pairs_seeds_and_skips_what_does_not_depend_on_them():
    egos = {"a": [(1, 10), (2, 20)], "b": [(3, 30)]}
    runs = table1.grid(["cfm-km-pl", "idm", "expert"], ["replay", "sumo", "cfm-km-pl", "dfm-km-mpc"],
                       [1, 2, 3], egos, 1500, {"*/dfm-km-mpc": table1.Scale(2, 7)})
    cells = {}
    for r in runs:
        cells.setdefault((r.method, r.traffic), set()).add(r.seed)
    assert cells == {("cfm-km-pl", t): {1, 2, 3} for t in ("replay", "sumo", "cfm-km-pl", "dfm-km-mpc")} | {
        ("idm", "replay"): {1}, ("idm", "sumo"): {1, 2, 3}, ("idm", "cfm-km-pl"): {1, 2, 3},
        ("idm", "dfm-km-mpc"): {1}, ("expert", "replay"): {1}}
    # Every ego in the full columns; the scaled column takes the first 2 egos in turn from each slot,
    # capped at 7 steps; a --max-steps below 1500 caps every column.
    assert [(r.slot, r.vehicle_id) for r in runs if r.method == "idm" and r.traffic == "replay"] == [
        ("a", 1), ("b", 3), ("a", 2)]
    mpc = [r for r in runs if r.traffic == "dfm-km-mpc" and r.method == "idm"]
    assert [(r.slot, r.vehicle_id, r.max_steps, r.capped) for r in mpc] == [
        ("a", 1, 7, True), ("b", 3, 7, True)]
    assert all(r.max_steps == 1500 and not r.capped for r in runs if r.traffic != "dfm-km-mpc")
    # Method and cell limits: the smallest that apply.
    lim = table1.grid(["idm", "expert"], ["replay", "sumo"], [1], egos, 1500,
                      {"idm/*": table1.Scale(2), "idm/sumo": table1.Scale(1, 50),
                       "*/sumo": table1.Scale(3, 80)})
    assert [(r.method, r.traffic, r.vehicle_id, r.max_steps) for r in lim] == [
        ("idm", "replay", 1, 1500), ("expert", "replay", 1, 1500), ("idm", "replay", 3, 1500),
        ("expert", "replay", 3, 1500), ("expert", "replay", 2, 1500), ("idm", "sumo", 1, 50)]
    short = table1.grid(["idm"], ["replay", "dfm-km-mpc"], [1], egos, 10,
                        {"*/dfm-km-mpc": table1.Scale(1, 70)})
    # 'dfm-km-mpc' names a method and a traffic: a bare name is the traffic column, METHOD/* the method.
    got = table1.parse_scale(["dfm-km-mpc=1", "dfm-km-mpc/*=2:9", "idm/sumo=0:s2+3"], ["dfm-km-mpc", "idm"],
                             ["sumo", "dfm-km-mpc"])
    assert got == {"*/dfm-km-mpc": table1.Scale(1), "dfm-km-mpc/*": table1.Scale(2, 9),
                   "idm/sumo": table1.Scale(0, None, (2, 3))}
    # Seeds: a column on seed 2 only; a seed-free cell there runs its first allowed seed; 0 leaves a cell out.
    few = table1.grid(["cfm-pl", "idm", "expert"], ["replay", "dfm-km-mpc"], [1, 2, 3], egos, 1500,
                      {"*/dfm-km-mpc": table1.Scale(1, 30, (2, 3)), "expert/replay": table1.Scale(0)})
    assert sorted({(r.method, r.traffic, r.seed) for r in few if r.traffic == "dfm-km-mpc"}) == [
        ("cfm-pl", "dfm-km-mpc", 2), ("cfm-pl", "dfm-km-mpc", 3), ("idm", "dfm-km-mpc", 2)]
    assert not [r for r in few if r.method == "expert"]
    assert [(r.traffic, r.max_steps, r.capped) for r in short] == [("replay", 10, True)] * 3 + [
        ("dfm-km-mpc", 10, True)]
    assert len({(r.method, r.traffic, r.seed, r.slot, r.vehicle_id) for r in runs}) == len(runs)


def test_episode_keys_name_the_ego_and_traffic_policy_seeds(ego_list, slot_dir, world):
    egos = {SLOT: [tuple(e) for e in json.loads(ego_list.read_text())["egos"][SLOT][:1]]}
    runs = table1.grid(["cfm-km-pl", "idm"], ["replay", "cfm-pl"], [1, 2], egos, 1500, {})
    tasks, cells = table1.build_tasks(runs, str(slot_dir))
    assert len({t.key.id() for t in tasks}) == len(tasks) == len(cells) == 4 + 1 + 2
    for t in tasks:
        label, traffic, seed, cap = cells[t.key.id()]
        assert t.key.seed == seed and cap is None and t.config.max_steps == 1500
        if label == "cfm-km-pl":
            assert t.key.checkpoint == file_hash(ASSETS / f"cfm-km-pl-cpu-s{seed}.safetensors")
        if traffic == "cfm-pl":
            assert t.key.traffic.startswith(f"cfm-pl@cfm-pl-cpu-s{seed}#")
        assert t.key.data_hash == world.identity(SLOT)["data_hash"]
    # The warped-log column: every other car is the warped-log CFM-KM PL of the run's seed.
    warped = table1.grid(["idm"], ["cfm-km-pl:warped"], [1, 3], egos, 1500, {})
    tasks, cells = table1.build_tasks(warped, str(slot_dir))
    assert sorted(t.key.traffic.split("#")[0] for t in tasks) == [
        "cfm-km-pl@cfm-km-pl-warped-cpu-s1", "cfm-km-pl@cfm-km-pl-warped-cpu-s3"]
    assert {cells[t.key.id()][1] for t in tasks} == {"cfm-km-pl:warped"}


def test_a_rerun_runs_nothing_new_and_the_table_counts_only_the_grid(ego_list, slot_dir, tmp_path, capsys):
    out, table, png = tmp_path / "r.jsonl", tmp_path / "t.md", tmp_path / "p.png"
    args = ["--methods", "idm,cfm-km-pl", "--traffic", "replay", "--seeds", "1,2", "--episodes", "2",
            "--max-steps", "3", "--egos-file", str(ego_list), "--data", str(slot_dir), "--out", str(out),
            "--table", str(table), "--plot", str(png), "--no-progress"]
    assert table1.main(args) == 0
    first = out.read_text()
    assert len(first.splitlines()) == 2 + 2 * 2  # idm: seed 1 only; cfm-km-pl: 2 seeds, 2 egos each
    assert "6 episodes in the grid, 6 to run" in capsys.readouterr().out
    assert table1.main(args) == 0
    assert out.read_text() == first
    printed = capsys.readouterr().out
    assert "6 episodes in the grid, 0 to run" in printed
    assert "| cfm-km-pl | replay | 2 | 2 | ≤ 3 |" in printed
    # Beside the table, the run's config: its arguments and the grid's cells.
    config = json.loads((tmp_path / "t.config.json").read_text())
    assert config["arguments"]["seeds"] == "1,2" and config["episodes_in_grid"] == 6
    assert [(c["method"], c["seed"], c["episodes"]) for c in config["cells"]] == [
        ("cfm-km-pl", 1, 2), ("cfm-km-pl", 2, 2), ("idm", 1, 2)]
    # Another step cap: the records that timed out at 3 steps do not stand in for 4-step runs.
    steps4 = [a if a != "3" else "4" for a in args]
    assert table1.main(steps4 + ["--report"]) == 0
    assert "6 of the grid's 6 episodes have no record yet" in capsys.readouterr().out
    # A smaller grid on the same file: its table holds only its own records.
    assert table1.main(args[:5] + ["1"] + args[6:] + ["--report"]) == 0
    rows = [line for line in table.read_text().splitlines() if line.startswith("| idm") or
            line.startswith("| cfm-km-pl")]
    assert [r.split(" | ")[2:5] for r in rows] == [["1", "2", "≤ 3"], ["1", "2", "≤ 3"]]
    assert png.read_bytes()[:4] == b"\x89PNG"


def _record(method, traffic, seed, vid, outcome, tc=0, tor=0, controller=None):
    key = EpisodeKey(SLOT, vid, controller or method, traffic, seed, 100)
    return EpisodeResult.from_key(
        key, outcome=outcome, success=outcome == "success",
        collision="ahead" if outcome == "collision" else "", collision_with="",
        off_road=outcome == "off_road", steps=10, time_s=1.0, distance_m=10.0, mean_speed=10.0,
        cost_proximity=0.0, cost_lane=0.0, cost_offroad=0.0, ms_per_step=1.0, ms_controller=0.5,
        sumo_collisions=0, final_x=50.0, traffic_collisions=tc, traffic_off_road=tor)


def test_table_and_plot_from_synthetic_records(tmp_path):
    from cosim.eval.table_writers import render
    from cosim.eval.tables import table

    # cfm-km-pl in cfm-km-pl traffic: seed 1 fails 2 of 4 (one collision, one off-road), seed 2 1 of 4
    # (a timeout); traffic crashes 4 and 0 in total.  idm in capped dfm-km-mpc traffic: 1 timeout (not a
    # failure at the cap) and 1 collision.
    recs, cells = [], {}
    plan = {1: ["collision", "off_road", "success", "success"],
            2: ["timeout", "success", "success", "success"]}
    for seed, outcomes in plan.items():
        for i, o in enumerate(outcomes):
            crashes = 2 if seed == 1 and i < 2 else 0
            r = _record("cfm-km-pl", "cfm-km-pl@x", seed, i + 1, o, tc=crashes)
            recs.append(r)
            cells[r.key_id()] = ("cfm-km-pl", "cfm-km-pl", seed, None)
    for i, o in enumerate(["timeout", "collision"]):
        r = _record("idm", "dfm-km-mpc", 1, i + 1, o, tor=3)
        recs.append(r)
        cells[r.key_id()] = ("idm", "dfm-km-mpc", 1, 20)
    stray = _record("idm", "dfm-km-mpc", 1, 99, "collision")  # not in the grid: not counted
    err = EpisodeResult.failed(EpisodeKey(SLOT, 5, "idm", "dfm-km-mpc", 1, 100), "boom")
    cells[err.key_id()] = ("idm", "dfm-km-mpc", 1, 20)
    summaries = table1.report(recs + [stray, err], cells, ["cfm-km-pl", "idm"], list(table1.TRAFFIC))
    a, b = summaries
    assert (a.method, a.traffic, a.seeds, a.episodes) == ("cfm-km-pl", "cfm-km-pl", (1, 2), (4, 4))
    assert a.failure.mean == pytest.approx(37.5) and a.failure.std == pytest.approx(17.6777, abs=1e-3)
    assert (a.collision.mean, a.off_road.mean, a.timeout.mean) == (12.5, 12.5, 12.5)
    assert a.traffic_collisions.mean == pytest.approx(0.5) and a.traffic_collisions.std == pytest.approx(
        0.7071, abs=1e-3)
    assert (b.seeds, b.episodes, b.capped, b.failure.mean, b.timeout.mean) == ((1,), (2,), 20, 50.0, 50.0)
    assert b.traffic_off_road.mean == 3.0
    text = render(table(summaries, traffic_columns=True), "md")
    assert "| cfm-km-pl | cfm-km-pl | 2 | 4 | full | 37.5 ± 17.7 | [12.5, 75.0] | 3 / 8 | [13.7, 69.4] | " \
           "12.5 ± 17.7 | 12.5 ± 17.7 | 12.5 ± 17.7 | 0.50 ± 0.71 | 0.00 ± 0.00 | 1-10 (range) |" in text
    assert "| idm | dfm-km-mpc | 1 | 2 | ≤ 20 | 50.0 ± 0.0 | [0.0, 100.0] | 1 / 2 | [9.5, 90.5] |" in text
    assert a.failure_wilson == pytest.approx((13.68, 69.43), abs=0.01)
    png = tmp_path / "p.png"
    table1.plot(summaries, png, "t")
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_quick_overrides_the_scale_of_the_columns_asked_for():
    a = table1.parse_args(["--quick", "--out", "x", "--episodes", "9", "--traffic", "replay,dfm-km-mpc-fast"])
    assert (a.episodes, a.seeds, a.max_steps, a.scale) == (1, "1", 60, ["dfm-km-mpc-fast=1:20"])
    assert table1.parse_args(["--quick", "--out", "x", "--traffic", "replay"]).scale == []


@pytest.mark.parametrize("extra,match", [
    (["--methods", "nope"], "--methods 'nope': unknown"),
    (["--traffic", "idm"], "--traffic 'idm': unknown"),
    (["--seeds", "0"], "--seeds '0'"),
    (["--seeds", "a"], "integers"),
    (["--scale", "dfm-km-mpc=x"], "NAME=EPISODES"),
    (["--scale", "sumo=1:2:3"], "NAME=EPISODES"),
    (["--scale", "sumo=1:sx"], "NAME=EPISODES"),
    (["--scale", "sumo=-1"], "must be >= 0"),
    (["--scale", "sumo=1:0"], "must be >= 1"),
    (["--scale", "idm/nope=1"], "NAME must be"),
    (["--scale", "idm=1"], "NAME must be"),
    (["--scale", "*/*=1"], "NAME must be"),
    (["--traffic", "replay", "--scale", "sumo=1"], "not in --methods / --traffic"),
    (["--episodes", "0"], "--episodes 0"),
    (["--slots", "0400-0415"], "not in the test-ego list"),
])
def test_bad_input_is_one_line_and_exit_2(ego_list, slot_dir, tmp_path, capsys, extra, match):
    out = tmp_path / "r.jsonl"
    rc = table1.main(["--egos-file", str(ego_list), "--data", str(slot_dir), "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and match in err and err.count("\n") == 1 and not out.exists()


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed")
def test_ray_backend_gives_the_process_backends_records(ego_list, slot_dir, tmp_path):
    base = ["--methods", "idm", "--traffic", "replay,sumo", "--seeds", "1", "--episodes", "1",
            "--max-steps", "5", "--egos-file", str(ego_list), "--data", str(slot_dir), "--no-progress"]
    a, b = tmp_path / "ray.jsonl", tmp_path / "seq.jsonl"
    assert table1.main(base + ["--backend", "ray", "--out", str(a)]) == 0
    assert table1.main(base + ["--out", str(b)]) == 0
    strip = ("code_version", "ms_per_step", "ms_controller")

    def rows(p):
        return sorted(json.dumps({k: v for k, v in json.loads(x).items() if k not in strip}, sort_keys=True)
                      for x in p.read_text().splitlines())

    assert rows(a) == rows(b) and len(rows(a)) == 2


if __name__ == "__main__":
    sys.exit(pytest.main([__file__]))
