"""Forward-model training: the tiny preset overfits one batch; a killed run resumes bit-identically;
bad input exits 2 with one line."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from ppuu.models import load_forward_model, model_config, train_config
from ppuu.train.forward import SyntheticSource, evaluate, train_forward_model

ROOT = Path(__file__).resolve().parents[2]


def _script():
    """The command of scripts/train_forward_model.py (cosim.cli.train_forward_model)."""
    from cosim.cli import train_forward_model

    return train_forward_model


def _losses(path: Path) -> list[float]:
    with open(path / "log.csv", newline="") as f:
        return [float(r["loss"]) for r in csv.DictReader(f)]


def test_tiny_preset_overfits_one_batch(tmp_path):
    torch.set_num_threads(1)
    rc = _script().main(["--model", "cfm", "--preset", "tiny", "--synthetic", "--overfit", "--out",
                         str(tmp_path), "--quiet", "--steps", "60"])
    assert rc == 0
    losses = _losses(tmp_path)
    assert len(losses) == 60
    assert losses[0] / min(losses[-10:]) >= 10.0, (losses[0], losses[-10:])
    meta = json.loads((tmp_path / "model.json").read_text())
    assert meta["provenance"]["steps"] == 60 and meta["provenance"]["seed"] == 0
    assert "--overfit" in meta["provenance"]["command"]
    assert (tmp_path / "strip.png").stat().st_size > 0
    with open(tmp_path / "val.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1 and "vehicle_mse_t3" in rows[0]


def _train(out, stop_after=None, steps=24, variant="cfm-km"):
    import dataclasses

    tcfg = dataclasses.replace(train_config("tiny"), deterministic_steps=steps // 2,
                               latent_steps=steps - steps // 2, val_every=8)
    return train_forward_model(model_config("tiny", variant), tcfg, SyntheticSource(3), out, seed=3,
                               progress=False, stop_after=stop_after)


def test_killed_run_resumes_to_the_same_weights(tmp_path):
    torch.set_num_threads(1)
    full = _train(tmp_path / "full")
    part = tmp_path / "part"
    first = _train(part, stop_after=8)
    assert first.steps == 8 and not (part / "model.safetensors").exists()
    # A kill after the checkpoint leaves log rows the checkpoint does not cover: the resume drops them.
    with open(part / "log.csv", "a") as f:
        f.write("8,deterministic,9,9,nan,nan,1,1\n9,deterministic,9,9,nan,nan,1,1\n")
    resumed = _train(part)
    assert resumed.steps == full.steps == 24 and resumed.latent_start_step == full.latent_start_step == 12
    a, b = load_file(str(tmp_path / "full" / "model.safetensors")), load_file(str(part / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert _losses(tmp_path / "full") == _losses(part)
    # The final checkpoint reproduces its recorded validation metric.
    model = load_forward_model(part / "model")
    src = SyntheticSource(3)
    val = evaluate(model, src.val_batch(4, 20, 3))
    meta = json.loads((part / "model.json").read_text())
    assert val["vehicle_mse_mean"] == pytest.approx(meta["provenance"]["val"]["vehicle_mse_mean"], rel=1e-6)


def test_resume_with_other_settings_is_refused(tmp_path, capsys):
    torch.set_num_threads(1)
    main = _script().main
    out = str(tmp_path / "run")
    args = ["--model", "dfm-km", "--preset", "tiny", "--synthetic", "--out", out, "--quiet", "--steps", "4"]
    assert main(args) == 0
    assert main(args + ["--seed", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a run with other settings" in err[0]


def test_bad_input_exits_2(tmp_path, capsys):
    main = _script().main
    assert main(["--model", "cfm", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    assert main(["--model", "cfm", "--data", str(tmp_path), "--overfit", "--out", str(tmp_path / "o")]) == 2
    assert "--overfit" in capsys.readouterr().err
    assert main(["--model", "cfm", "--synthetic", "--minutes", "0", "--out", str(tmp_path / "o")]) == 2
