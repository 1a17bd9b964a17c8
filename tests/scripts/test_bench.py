"""scripts/bench.py --quick: every figure is measured and the JSON is written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_bench_quick_writes_json(slot_dir, tmp_path):
    out = tmp_path / "bench.json"
    cmd = [sys.executable, str(ROOT / "scripts" / "bench.py"), "--quick", "--data", str(slot_dir),
           "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(out.read_text())
    for k in ("sumo_raw", "replay_floor", "cosim_replay", "cosim_sumo", "cosim_agents", "render",
              "dfm_km_mpc"):
        assert k in res
    agents = res["cosim_agents"]
    assert agents["mean_agents"] > 20 and agents["vehicles"].startswith("idm=")  # many agents, one act
    assert set(agents["ms_parts"]) >= {"render", "sumo", "place", "judge", "observe", "traffic_act"}
    assert res["replay_floor"]["mean_vehicles"] > 20
    assert res["ratio_cosim_replay_to_floor"] > 0  # a figure, not a timing assertion
    assert res["dfm_km_mpc"]["batch_1"]["optimise_ms"] > 0
    # `--suite all`'s target reads this suite's real output (cosim.bench.targets).
    from cosim.bench.targets import assemble_targets

    target = assemble_targets({"cosim": res})["replay_over_floor"]
    assert target["value"] == res["ratio_cosim_replay_to_floor"]


def test_bench_agents_suite_quick(slot_dir, tmp_path):
    """`--suite agents --quick`: ~150 IDM-, CFM-KM-PL- (cpu and paper presets) and DFM-KM-MPC-driven
    vehicles, one act each step; the policies' profiles (structure only, no timed assertion)."""
    out = tmp_path / "agents.json"
    cmd = [sys.executable, str(ROOT / "scripts" / "bench.py"), "--suite", "agents", "--quick", "--data",
           str(slot_dir), "--json", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(out.read_text())
    assert res["cfm_km_pl"]["traffic"].startswith("cfm-km-pl@cfm-km-pl-cpu-s1#")  # the canonical key
    for k, prefix in (("idm", "idm="), ("cfm_km_pl", "cfm-km-pl@"), ("dfm_km_mpc", "dfm-km-mpc="),
                      ("dfm_km_mpc_fast", "dfm-km-mpc-fast=")):
        a = res[k]
        assert a["vehicles"].startswith(prefix) and a["mean_agents"] > 20 and a["act_calls"] >= 1, a
        assert a["ms_per_step"] > 0 and "traffic_act" in a["ms_parts"]  # figures, not timing assertions
    assert set(res["dfm_km_mpc"]["planner_ms"]) == {"predict", "optimise"}
    # The paper-preset policy (random initialisation, said so), default and channels-last layouts.
    for k in ("cfm_km_pl_paper", "cfm_km_pl_paper_channels_last"):
        a = res[k]
        assert a["traffic"].startswith("cfm-km-pl@TMP/cfm-km-pl-paper-random-s0#"), a["traffic"]
        assert a["mean_agents"] > 20 and a["act_calls"] >= 1 and "traffic_act" in a["ms_parts"]
    assert res["cfm_km_pl_paper"]["preset"] == "paper" and "random" in res["cfm_km_pl_paper"]["weights"]
    il = res["policy_interleaved"]
    assert set(il["ms_median"]) == {"paper_1thread", "paper_channels_last_1thread", "paper_2threads",
                                    "cpu_1thread", "sgemm_2048_1thread"}
    assert all(len(v) == il["rounds"] for v in il["ms"].values())
    prof = res["policy_profiles"]
    paper = prof["paper_1thread"]
    assert paper["macs_per_vehicle"]["total"] > 100e6 > 10 * prof["cpu_1thread"]["macs_per_vehicle"]["total"]
    assert {"to_float", "encoder.net.0", "encoder.net.3", "encoder.net.6", "state_encoder", "proj",
            "fc"} <= set(paper["ms"])
    assert prof["paper_bf16_small"]["autocast_bf16"] and prof["paper_channels_last_1thread"]["channels_last"]
    assert max(prof["paper_channels_last_max_action_diff"]) < 1e-4  # rounding only
    assert max(prof["paper_bf16_max_action_diff"]) < 0.5  # measured, reported: bf16 is opt-in
    # `--suite all`'s targets read this suite's real output (cosim.bench.targets).
    from cosim.bench.targets import assemble_targets

    t = assemble_targets({"agents": res})
    assert t["policy_over_idm_step"]["value"] == res["cfm_km_pl"]["ms_per_step"] / res["idm"]["ms_per_step"]
    assert t["policy_act_ms"]["value"] == res["cfm_km_pl"]["ms_parts"]["traffic_act"]
