"""scripts/train_policy.py: a tiny synthetic run end to end, and bad flags as one line with exit status 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from ppuu.models import ForwardModel, model_config, save_forward_model
from ppuu.train.synthetic import NORMALISER

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_fm(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("fm") / "cfm-km"
    save_forward_model(path, ForwardModel(model_config("tiny", "cfm-km"), NORMALISER))
    return path


def test_a_tiny_run_writes_its_model_with_the_command_and_the_warm_start(tiny_fm, tmp_path, capsys,
                                                                         load_script):
    out = tmp_path / "run"
    args = ["--method", "cfm-km-pl", "--fm", str(tiny_fm), "--preset", "tiny", "--synthetic", "--seed", "2",
            "--steps", "6", "--imitation-steps", "3", "--val-every", "3", "--out", str(out), "--quiet"]
    assert load_script("train_policy").main(args) == 0
    assert "cfm-km-pl (tiny, seed 2): 6 steps" in capsys.readouterr().out
    prov = json.loads((out / "model.json").read_text())["provenance"]
    assert prov["command"].endswith(" ".join(args)) and prov["steps"] == 6
    assert prov["run"]["train"]["imitation_steps"] == 3 and prov["fm"]["variant"] == "cfm-km"


@pytest.mark.parametrize("extra, message", [
    (["--closed-loop", "2", "--closed-loop-every", "7"], "--closed-loop-every 7: not a multiple"),
    (["--closed-loop", "-1"], "--closed-loop: must be >= 0"),
    (["--imitation-steps", "-1"], "--imitation-steps: must be >= 0"),
    (["--steps", "0"], "--steps: must be >= 1"),
])
def test_bad_flags_are_one_line_and_exit_2(tiny_fm, tmp_path, capsys, extra, message, load_script):
    args = ["--method", "cfm-km-pl", "--fm", str(tiny_fm), "--preset", "tiny", "--synthetic",
            "--val-every", "3", "--out", str(tmp_path / "run"), "--quiet", *extra]
    assert load_script("train_policy").main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and message in err[-1]
    assert not (tmp_path / "run" / "model.json").exists()
