"""bench.py --suite highway / --suite all (cosim.bench.highway, cosim.bench.targets): the skip line without
highway-env, the targets read from the suites' results, the suite-all JSON, and a tiny real comparison
where highway-env is installed."""

from __future__ import annotations

import importlib.util
import json
import sys

import pytest

from cosim.bench.targets import NOT_IN_BENCH, TARGETS, assemble_targets, summary_lines
from cosim.cli import bench as cli_bench

HAVE_HIGHWAY_ENV = importlib.util.find_spec("highway_env") is not None


def _fake_results(highway: dict) -> dict:
    """The keys the targets read, with values chosen on both sides of their bounds."""
    return {
        "agents": {"idm": {"ms_per_step": 20.0},
                   "cfm_km_pl": {"ms_per_step": 30.0, "ms_parts": {"traffic_act": 8.0}, "mean_agents": 150}},
        "cosim": {"ratio_cosim_replay_to_floor": 1.5},
        "split": {"recompute_s": 7.7, "load_logs_s": 30.0},
        "mpc": {"ratio": 0.06, "ratio_cpu": 0.05},
        "highway": highway,
    }


def _no_highway_env(monkeypatch):
    # A None entry makes `import highway_env` raise ImportError, as on a machine without the extra.
    monkeypatch.setitem(sys.modules, "highway_env", None)


def test_highway_suite_without_highway_env_prints_one_skip_line_and_exits_0(monkeypatch, capsys, tmp_path):
    _no_highway_env(monkeypatch)

    def must_not_run(*args, **kwargs):
        raise AssertionError("the comparison ran without highway-env")

    monkeypatch.setattr("cosim.bench.highway.bench_highway_comparison", must_not_run)
    out = tmp_path / "hw.json"
    assert cli_bench.main(["--suite", "highway", "--json", str(out), "--data", str(tmp_path / "none")]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("highway suite skipped: highway-env is not installed")
    assert 'pip install -e ".[highway]"' in lines[0]
    assert json.loads(out.read_text()) == {"skipped": lines[0]}


def test_targets_from_results_met_not_met_and_not_measured():
    t = assemble_targets(_fake_results({"skipped": "highway suite skipped: no highway-env"}))
    assert set(t) == set(TARGETS)
    policy = t["policy_over_idm_step"]
    assert policy["value"] == pytest.approx(1.5) and policy["met"] is False
    assert t["policy_act_ms"]["value"] == 8.0 and t["policy_act_ms"]["met"] is True  # the bound itself is met
    assert t["replay_over_floor"]["met"] is False
    assert t["split_s"]["value"] == 7.7 and t["split_s"]["met"] is True
    assert t["dfm_over_cfm_km_mpc"]["value"] == 0.06 and t["dfm_over_cfm_km_mpc"]["met"] is False
    hw = t["cosim_over_highway_env_per_vehicle"]
    assert hw["value"] is None and hw["met"] is None and "no highway-env" in hw["note"]
    assert t["learning_data_build"]["met"] is None and t["learning_data_build"]["source"] == NOT_IN_BENCH
    # ">=" targets: above the bound met, below not.
    for ratio, met in ((30.0, True), (25.0, True), (20.0, False)):
        t = assemble_targets(_fake_results({"ratio_per_vehicle": ratio}))
        assert t["cosim_over_highway_env_per_vehicle"]["met"] is met
    lines = summary_lines(t)
    assert len(lines) == len(TARGETS) and any("NOT met" in x for x in lines)


def test_targets_of_a_missing_suite_are_not_measured():
    t = assemble_targets({})
    assert all(v["value"] is None and v["met"] is None for v in t.values())
    assert "no agents.cfm_km_pl.ms_per_step" in t["policy_over_idm_step"]["note"]


def _fake_suites(monkeypatch, fm=lambda quick, threads: {"fm": 1}) -> None:
    """Every suite of --suite all replaced by its fake figures (the real suites have tests of their own;
    the keys the targets read from them are checked against real output in test_bench.py)."""
    _no_highway_env(monkeypatch)
    fake = _fake_results({})
    monkeypatch.setattr("cosim.bench.cosim_suite.run_all", lambda world, slot, quick: fake["cosim"])
    monkeypatch.setattr("cosim.bench.cosim_suite.bench_learned_traffic",
                        lambda world, slot, quick: fake["agents"])
    mpc = {**fake["mpc"], "ratio_learned": 0.07}
    monkeypatch.setattr("cosim.bench.extras.bench_mpc_ratio", lambda world, slot, steps: mpc)
    monkeypatch.setattr("cosim.bench.extras.bench_split", lambda: fake["split"])
    monkeypatch.setattr("ppuu.bench.forward.bench_forward_models", fm)
    monkeypatch.setattr(cli_bench, "_print_cosim", lambda res: None)
    monkeypatch.setattr(cli_bench, "_print_agents", lambda res: None)
    monkeypatch.setattr("cosim.runtime.world.get_world", lambda data: object())


def test_suite_all_writes_one_json_with_every_suite_and_the_targets(monkeypatch, capsys, tmp_path):
    _fake_suites(monkeypatch)
    out = tmp_path / "all.json"
    assert cli_bench.main(["--suite", "all", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert {"cosim", "agents", "fm", "highway", "mpc", "split", "targets"} <= set(res)
    assert res["highway"]["skipped"].startswith("highway suite skipped")
    assert res["targets"]["split_s"]["met"] is True and res["targets"]["replay_over_floor"]["met"] is False
    assert res["targets"]["cosim_over_highway_env_per_vehicle"]["met"] is None
    printed = capsys.readouterr().out
    assert "issue 19 targets:" in printed and "policy_over_idm_step: 1.5 ratio" in printed


def test_suite_all_stopped_in_a_suite_keeps_the_figures_before_it(monkeypatch, tmp_path):
    def killed(quick, threads):
        raise KeyboardInterrupt

    _fake_suites(monkeypatch, fm=killed)  # the forward models come last
    out = tmp_path / "all.json"
    with pytest.raises(KeyboardInterrupt):
        cli_bench.main(["--suite", "all", "--json", str(out)])
    res = json.loads(out.read_text())
    assert "fm" not in res and res["targets"]["split_s"]["value"] == 7.7
    assert res["targets"]["dfm_over_cfm_km_mpc"]["met"] is False
    assert [p.name for p in tmp_path.iterdir()] == ["all.json"]  # no temporary file left


def test_cosim_counterpart_counts_the_vehicles_sumo_simulates(world):
    """The co-simulation side: SUMO-driven traffic, every vehicle in the network counted each step."""
    from cosim.bench.cosim_suite import _busy_vehicle
    from cosim.bench.highway import bench_cosim_sumo_vehicles

    vid = _busy_vehicle(world, "0500-0515")
    r = bench_cosim_sumo_vehicles(world, "0500-0515", vid, 10)
    assert r["steps"] == 10 and r["mean_vehicles"] > 20
    assert r["agent_steps_per_s"] == pytest.approx(r["mean_vehicles"] * r["steps_per_s"])
    assert 0 < r["cpu_ms_per_step"] < 10 * r["ms_per_step"]  # the thread's CPU time between steps
    assert r["agent_steps_per_cpu_s"] == pytest.approx(r["mean_vehicles"] * 1e3 / r["cpu_ms_per_step"])


@pytest.mark.skipif(not HAVE_HIGHWAY_ENV, reason='highway-env not installed (pip install -e ".[highway]")')
def test_highway_env_tiny_real_run():
    from cosim.bench.highway import HighwayEnvConfig, bench_highway_env

    r = bench_highway_env(HighwayEnvConfig(steps=5))
    assert r["version"].startswith("1.12")
    assert r["steps"] == 5 and r["observation_shape"] == [5, 5]  # the ego and 4 neighbours, 5 features
    assert r["mean_vehicles"] == 51  # highway-v0's 50 others and the ego, none leaves in 0.5 s
    assert r["agent_steps_per_s"] == pytest.approx(r["mean_vehicles"] * r["steps_per_s"])
    assert 0 < r["cpu_ms_per_step"] and r["resets"] == 0


@pytest.mark.slow
def test_mpc_ratio_of_the_two_planners_on_recorded_observations(world):
    """cosim.bench.extras.bench_mpc_ratio: one warm-up and one timed step each (~10-20 s: CFM-KM MPC)."""
    from cosim.bench.extras import bench_mpc_ratio

    r = bench_mpc_ratio(world, "0500-0515", steps=1)
    ctl = r["detail"]["controllers"]
    assert r["ratio"] == pytest.approx(ctl["dfm_km_mpc_same_fm"]["ms"] / ctl["cfm_km_mpc"]["ms"])
    assert r["ratio_learned"] == pytest.approx(ctl["dfm_km_mpc_learned"]["ms"] / ctl["cfm_km_mpc"]["ms"])
    assert r["detail"]["identical"] and 0 < r["ratio_cpu"] < 1


@pytest.mark.slow
def test_split_recomputation_is_timed_apart_from_reading_the_logs():
    """cosim.bench.extras.bench_split on the committed list's three 15-minute recordings (recorded into
    the cache first where absent: minutes on a fresh machine)."""
    from cosim.bench.extras import bench_split
    from cosim.learn.egos import DEFAULT_PATH, EgoList

    r = bench_split()
    assert r["slots"] == list(EgoList.load(DEFAULT_PATH).slots)  # the committed list's 3 slots
    assert r["episodes"] > 1000 and r["recompute_s"] > 0 and r["load_logs_s"] > 0
