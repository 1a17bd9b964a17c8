"""scripts/policy_crash_table.py: seeds from the checkpoint hash, mean ± std over them (cosim.eval.tables)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from cosim.runtime.results import EpisodeKey, EpisodeResult, append_result
from cosim.runtime.specs import file_hash
from ppuu.models.policy import ASSETS

ROOT = Path(__file__).resolve().parents[2]


def _record(seed: int, vid: int, outcome: str, checkpoint: str | None = None) -> EpisodeResult:
    ck = checkpoint or file_hash(ASSETS / f"cfm-pl-cpu-s{seed}.safetensors")
    return EpisodeResult.from_key(
        EpisodeKey("0500-0515", vid, "cfm-pl", "replay", 0, 10, checkpoint=ck), outcome=outcome,
        success=outcome == "success", collision="", collision_with="", off_road=outcome == "off_road",
        steps=5, time_s=0.5, distance_m=5.0, mean_speed=10.0, cost_proximity=0.0, cost_lane=0.0,
        cost_offroad=0.0, ms_per_step=1.0, ms_controller=0.5, sumo_collisions=0, final_x=20.0)


def test_rows_split_by_checkpoint_seed(tmp_path, load_script):
    path, table = tmp_path / "r.jsonl", tmp_path / "t.md"
    # Seed 1: 1 of 2 off-road; seed 2: 2 of 2 collisions; a record of an unknown checkpoint is left out.
    for r in (_record(1, 1, "off_road"), _record(1, 2, "success"), _record(2, 1, "collision"),
              _record(2, 2, "collision"), _record(3, 1, "collision", checkpoint="0" * 16)):
        append_result(path, r)
    assert load_script("policy_crash_table").main([str(path), "--table", str(table)]) == 0
    row = [line for line in table.read_text().splitlines() if line.startswith("| cfm-pl")]
    # Bootstrap: seed 1's mean is 0, 0.5 or 1, seed 2's always 1 -> [50, 100]; Wilson of 3 / 4.
    assert row == ["| cfm-pl | replay | 2 | 2 | 75.0 ± 35.4 | [50.0, 100.0] | 3 / 4 | [30.1, 95.4] | "
                   "50.0 ± 70.7 | 25.0 ± 35.4 | 0.0 ± 0.0 | 25.2 ± 3.0 |"]
    config = json.loads((tmp_path / "t.config.json").read_text())
    assert config["arguments"]["records"] == [str(path)] and config["cells"][0]["seeds"] == [1, 2]
    # The same table as CSV (by the suffix) and LaTeX (by --format).
    assert load_script("policy_crash_table").main([str(path), "--table", str(tmp_path / "t.csv")]) == 0
    rows = list(csv.reader((tmp_path / "t.csv").open()))
    assert rows[1][:8] == ["cfm-pl", "replay", "2", "2", "75.0 ± 35.4", "[50.0, 100.0]", "3 / 4",
                           "[30.1, 95.4]"]
    assert load_script("policy_crash_table").main([str(path), "--table", str(tmp_path / "t.txt"),
                                                   "--format", "latex"]) == 0
    tex = (tmp_path / "t.txt").read_text()
    assert tex.startswith("\\begin{tabular}{" + "l" * 2 + "r" * 9 + "l}")
