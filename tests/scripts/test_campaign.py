"""`i80-cosim campaign`: legs that continue from the previous leg, a killed leg resumed as it started, the
ledger, and selection (and shipping) by closed-loop driving rather than by the open-loop cost."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cosim.cli import campaign


@pytest.fixture(scope="module")
def tiny_ds(slot_dir, tmp_path_factory) -> Path:
    from cosim.learn.dataset_build import BuildConfig, build

    out = tmp_path_factory.mktemp("campaign") / "ds"
    build(BuildConfig(slots=("0500-0515",), out=out, data_dir=Path(slot_dir), max_vehicles=12, progress=False,
                      store_frames=False))
    return out


def _plan(tmp_path: Path) -> Path:
    plan = {"runs": [{"name": "a", "method": "dfm-km-pl", "fm": "dfm-km-cpu", "seed": 1,
                      "init": "dfm-km-pl-cpu-s1", "ship_name": "dfm-km-pl-test-s1",
                      "args": ["--preset", "cpu", "--world", "logged", "--n-pred", "3", "--batch-size", "2",
                               "--steps", "4", "--val-every", "2", "--imitation-steps", "0",
                               "--anchor-weight", "1.0"]}]}
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(plan))
    return path


@pytest.mark.slow  # two train-policy subprocesses: ~25 s idle, 80 s on a loaded machine
def test_each_invocation_adds_a_leg_that_starts_from_the_last(tiny_ds, tmp_path):
    plan, root, ledger = _plan(tmp_path), tmp_path / "runs", tmp_path / "ledger.jsonl"
    argv = ["--plan", str(plan), "--data", str(tiny_ds), "--root", str(root), "--minutes", "5",
            "--jobs", "1", "--ledger", str(ledger)]
    assert campaign.main(argv) == 0
    assert campaign.main(argv) == 0
    rows = campaign.read_ledger(ledger)
    assert [r["leg"] for r in rows] == [1, 2] and all(r["steps"] == 4 for r in rows)
    assert rows[0]["init"] == "dfm-km-pl-cpu-s1"
    assert rows[1]["init"] == str(root / "a" / "leg-1" / "model")
    # Leg 2 really started from leg 1's weights (its run settings name them).
    meta = json.loads((root / "a" / "leg-2" / "model.json").read_text())
    assert meta["provenance"]["run"]["init"]["weights_sha256"] == rows[0]["weights_sha256"]


def test_a_killed_leg_resumes_with_the_settings_it_started_with(tmp_path):
    run = campaign.load_plan(_plan(tmp_path))[0]
    root = tmp_path / "runs"
    leg = root / "a" / "leg-1"
    leg.mkdir(parents=True)
    (leg / "leg.json").write_text(json.dumps({"leg": 1, "init": "x", "minutes": 7.0}))
    got, settings = campaign.next_leg(root, run, minutes=60.0)
    assert got == leg and settings["minutes"] == 7.0 and settings["init"] == "x"
    (leg / "model.safetensors").write_bytes(b"")
    got, settings = campaign.next_leg(root, run, minutes=60.0)
    assert got.name == "leg-2" and settings == {"leg": 2, "init": str(leg / "model"), "minutes": 60.0}


def test_the_best_leg_is_chosen_by_closed_loop_driving_not_by_cost(tmp_path, monkeypatch, capsys):
    rows = [
        {"run": "a", "leg": 1, "closed_loop_success": 0.5, "closed_loop_failure": 0.5, "cost": 1.0,
         "dir": "d1"},
        {"run": "a", "leg": 2, "closed_loop_success": 0.83, "closed_loop_failure": 0.17, "cost": 9.0,
         "dir": str(tmp_path / "leg-2")},
        {"run": "a", "leg": 3, "closed_loop_success": 0.83, "closed_loop_failure": 0.0, "cost": 5.0,
         "dir": str(tmp_path / "leg-3")},
    ]
    assert campaign.best_leg(rows, "a")["leg"] == 3
    assert campaign.best_leg(rows, "b") is None
    ledger = tmp_path / "ledger.jsonl"
    for r in rows:
        campaign.append_ledger(ledger, r)
    plan = _plan(tmp_path)
    assert campaign.main(["--plan", str(plan), "--ledger", str(ledger), "--report"]) == 0
    table = capsys.readouterr().out
    assert table.count("| a |") == 3 and table.strip().splitlines()[-1].endswith("| * |")
    # --ship copies the best leg's checkpoint under the plan's ship name.
    (tmp_path / "leg-3").mkdir()
    for suffix in (".safetensors", ".json"):
        (tmp_path / "leg-3" / f"model{suffix}").write_text(f"leg3{suffix}")
    import ppuu.control.policy as pol

    monkeypatch.setattr(pol, "ASSETS", tmp_path / "assets")
    (tmp_path / "assets").mkdir()
    monkeypatch.setattr(campaign, "record_check", lambda run, path, leg: None)  # fake files: no policy
    assert campaign.main(["--plan", str(plan), "--ledger", str(ledger), "--ship"]) == 0
    assert (tmp_path / "assets" / "dfm-km-pl-test-s1.json").read_text() == "leg3.json"


def test_bad_plans_are_one_line_errors(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"runs": [{"name": "a"}]}')
    assert campaign.main(["--plan", str(bad), "--report"]) == 2
    assert "runs[0]: needs name, method, fm, seed, init" in capsys.readouterr().err
    bad.write_text("{")
    assert campaign.main(["--plan", str(bad), "--report"]) == 2
    assert f"{bad}:1: not valid JSON" in capsys.readouterr().err
