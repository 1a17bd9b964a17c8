"""The shipped forward-model checkpoints (ppuu/assets/forward) load and reproduce the metric recorded
beside them on the fixed val batch shipped with the tests, without the dataset: a shipped file can never
silently be a random initialisation or another run's weights."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import torch

from ppuu.models import ASSETS, VARIANTS, load_forward_model
from ppuu.train.quality import fixed_batch_metrics, priors_path

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted(ASSETS.glob("*.json"))


def test_one_shipped_model_per_variant_and_prior():
    kinds = sorted((json.loads(p.read_text())["config"]["variant"],
                    json.loads(p.read_text())["config"].get("prior", "last")) for p in SHIPPED)
    assert sorted({v for v, _ in kinds}) == sorted(VARIANTS) and len(set(kinds)) == len(kinds)


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_checkpoint_reproduces_its_recorded_metric(path):
    torch.set_num_threads(1)
    meta = json.loads(path.read_text())
    prov = meta["provenance"]
    for field in ("command", "seed", "training_seconds", "steps", "val", "shipped_batch", "code_version"):
        assert field in prov, field
    shipped = prov["shipped_batch"]
    batch = ROOT / shipped["file"]
    assert hashlib.sha256(batch.read_bytes()).hexdigest() == shipped["sha256"]
    if meta["config"].get("prior", "last") != "last":  # its constant-velocity frames, checked too
        assert hashlib.sha256(priors_path(batch).read_bytes()).hexdigest() == shipped["priors_sha256"]
    model = load_forward_model(path)
    got = fixed_batch_metrics(model, batch)
    want = shipped["metrics"]
    for key in ("vehicle_mse_mean", "image_mse_mean"):
        assert got[key] == pytest.approx(want[key], rel=1e-4, abs=1e-8), key
    assert got["vehicle_mse"] == pytest.approx(want["vehicle_mse"], rel=1e-4, abs=1e-8)
    # A trained model beats copying the last frame on its own validation sample (training record).
    assert prov["val"]["vehicle_mse_mean"] < prov["val"]["copy_last_vehicle_mse_mean"]
