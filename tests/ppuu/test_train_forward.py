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


def test_vehicle_weight_weighs_the_vehicle_channel_and_one_is_the_plain_mean():
    from ppuu.models import ForwardModel
    from ppuu.raster_spec import CH_VEHICLES
    from ppuu.train.forward import losses

    torch.manual_seed(0)
    src = SyntheticSource(3)
    model = ForwardModel(model_config("tiny", "dfm-km"), src.normaliser).eval()  # no dropout noise
    batch = src.val_batch(2, 20, 3)
    torch.manual_seed(1)
    plain = losses(model, batch, False, 0.0)["image"]
    torch.manual_seed(1)
    one = losses(model, batch, False, 0.0, vehicle_weight=1.0)["image"]
    torch.manual_seed(1)
    four = losses(model, batch, False, 0.0, vehicle_weight=4.0)["image"]
    with torch.no_grad():
        r = model.unroll(batch.context_images, batch.context_states, horizon=3)
        per_channel = ((r.images - batch.target_images) ** 2).mean((0, 1, 3, 4))
    assert torch.equal(plain, one)
    w = torch.ones_like(per_channel)
    w[CH_VEHICLES] = 4.0
    assert float(four.detach()) == pytest.approx(float((per_channel * w).sum() / w.sum()), rel=1e-6)
    assert float(four.detach()) != pytest.approx(float(plain.detach()), rel=1e-3)


def test_deterministic_only_n_pred_and_vehicle_weight_flags(tmp_path, capsys):
    torch.set_num_threads(1)
    main = _script().main
    out = tmp_path / "run"
    args = ["--model", "dfm-km", "--preset", "tiny", "--synthetic", "--out", str(out), "--quiet",
            "--steps", "6", "--deterministic-only", "--n-pred", "2", "--vehicle-weight", "5"]
    assert main(args) == 0
    meta = json.loads((out / "model.json").read_text())
    train = meta["provenance"]["run"]["train"]
    assert train["n_pred"] == 2 and train["vehicle_weight"] == 5.0 and train["latent_steps"] == 0
    assert meta["provenance"]["latent_start_step"] is None
    with open(out / "log.csv", newline="") as f:
        assert {r["phase"] for r in csv.DictReader(f)} == {"deterministic"}
    assert main(args[:-2] + ["--vehicle-weight", "0"]) == 2
    assert "--vehicle-weight" in capsys.readouterr().err
    assert main(args[:-4] + ["--n-pred", "0"]) == 2
    assert "--n-pred" in capsys.readouterr().err


def test_init_starts_a_new_leg_from_a_finished_run(tmp_path, capsys):
    torch.set_num_threads(1)
    main = _script().main
    base = ["--model", "dfm-km", "--preset", "tiny", "--synthetic", "--quiet"]
    first = tmp_path / "leg1"
    assert main(base + ["--out", str(first), "--steps", "4"]) == 0
    second = tmp_path / "leg2"
    assert main(base + ["--out", str(second), "--steps", "4", "--init", str(first / "model"),
                        "--stop-after", "0"]) == 0
    a, b = load_file(str(first / "model.safetensors")), load_file(str(second / "last.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # starts where leg 1 ended
    meta = json.loads((second / "last.json").read_text())
    assert meta["provenance"]["run"]["init"]["weights_sha256"] == json.loads(
        (first / "model.json").read_text())["weights_sha256"]
    assert main(base + ["--out", str(second), "--steps", "4", "--init", str(first / "model")]) == 0
    assert json.loads((second / "model.json").read_text())["provenance"]["steps"] == 4
    # Another architecture is refused with one line naming the file; so is a missing checkpoint.
    cfm = ["--model", "cfm", "--preset", "tiny", "--synthetic", "--quiet", "--steps", "2"]
    assert main(cfm + ["--out", str(tmp_path / "x"), "--init", str(first / "model")]) == 2
    assert "another architecture" in capsys.readouterr().err
    assert main(cfm + ["--out", str(tmp_path / "y"), "--init", str(tmp_path / "none")]) == 2
    assert "--init" in capsys.readouterr().err
