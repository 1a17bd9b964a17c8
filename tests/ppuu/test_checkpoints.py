"""Checkpoints: safetensors + JSON round trip, and every way a pair can be wrong is refused clearly."""

from __future__ import annotations

import json
import pickle

import pytest
import torch
from torch import nn

from ppuu import checkpoints
from ppuu.checkpoints import CheckpointError
from ppuu.models import ForwardModel, load_forward_model, model_config, save_forward_model
from ppuu.train.synthetic import NORMALISER, synthetic_batch


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    m = ForwardModel(model_config("tiny", "cfm"), NORMALISER).eval()
    jpath = save_forward_model(tmp_path / "fm", m, provenance={"seed": 0, "note": "test"})
    return m, tmp_path / "fm", jpath


def test_round_trip_is_bit_identical(saved):
    m, stem, jpath = saved
    assert jpath == stem.with_name("fm.json") and stem.with_name("fm.safetensors").exists()
    loaded = load_forward_model(stem.with_name("fm.safetensors"))
    assert loaded.config == m.config and loaded.normaliser == m.normaliser and not loaded.training
    b = synthetic_batch(2, 20, 3, torch.Generator().manual_seed(0))
    with torch.no_grad():
        r1 = m.unroll(b.context_images, b.context_states, actions=b.actions)
        r2 = loaded.unroll(b.context_images, b.context_states, actions=b.actions)
    assert torch.equal(r1.images, r2.images) and torch.equal(r1.states, r2.states)
    meta = json.loads(jpath.read_text())
    assert meta["kind"] == "forward-model" and meta["provenance"]["note"] == "test"
    assert meta["normaliser"]["state_std"] == list(NORMALISER.state_std)


def test_config_that_does_not_fit_the_weights_is_refused(saved):
    _, stem, jpath = saved
    meta = json.loads(jpath.read_text())
    meta["config"]["nfeature"] = 16
    jpath.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"fm\.safetensors: weights do not fit the configured model"):
        load_forward_model(stem)
    meta["config"]["nfeature"] = 8
    meta["config"]["variant"] = "dfm-km"
    jpath.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="config/weights mismatch"):
        load_forward_model(stem)


def test_weights_from_another_save_are_refused(saved, tmp_path):
    _, stem, _ = saved
    torch.manual_seed(1)
    other = ForwardModel(model_config("tiny", "cfm"), NORMALISER)
    save_forward_model(tmp_path / "other", other)
    (tmp_path / "other.safetensors").replace(stem.with_name("fm.safetensors"))
    with pytest.raises(CheckpointError, match="does not match weights_sha256"):
        load_forward_model(stem)


def test_missing_and_malformed_files(saved, tmp_path):
    _, stem, jpath = saved
    with pytest.raises(CheckpointError, match="nothere.json: checkpoint description not found"):
        load_forward_model(tmp_path / "nothere")
    stem.with_name("fm.safetensors").unlink()
    with pytest.raises(CheckpointError, match="weights file not found"):
        load_forward_model(stem)
    jpath.write_text("{not json")
    with pytest.raises(CheckpointError, match=r"fm\.json:1: not valid JSON"):
        load_forward_model(stem)
    jpath.write_text(json.dumps({"format": "other"}))
    with pytest.raises(CheckpointError, match="format"):
        load_forward_model(stem)


def test_a_pickle_is_never_loaded(saved):
    _, stem, jpath = saved
    wpath = stem.with_name("fm.safetensors")
    wpath.write_bytes(pickle.dumps({"w": torch.zeros(2)}))
    meta = json.loads(jpath.read_text())
    meta["weights_sha256"] = checkpoints.sha256_file(wpath)
    jpath.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="unreadable safetensors"):
        load_forward_model(stem)


def test_generic_modules_and_kinds(tmp_path):
    net = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    checkpoints.save_module(tmp_path / "pol", net, kind="policy", config={"hidden": 4})
    tensors, meta = checkpoints.load(tmp_path / "pol.json", kind="policy")
    fresh = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    checkpoints.load_state(fresh, tensors, tmp_path / "pol")
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), fresh.state_dict().values(),
                                                 strict=True))
    assert meta["config"] == {"hidden": 4}
    with pytest.raises(CheckpointError, match="kind: expected 'forward-model', got 'policy'"):
        load_forward_model(tmp_path / "pol")
    wrong = nn.Sequential(nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 2))
    with pytest.raises(CheckpointError, match="0.weight is"):
        checkpoints.load_state(wrong, tensors, tmp_path / "pol")


def test_the_same_weights_save_to_the_same_bytes(tmp_path):
    # The weights hash names a checkpoint in episode keys (`cfm-km-pl@...#HASH12`): saving the same tensors
    # again must give the same file, or a retrained-identical policy would look like another one.
    tensors = {"w": torch.arange(12.0).reshape(3, 4), "b": torch.ones(4)}
    saved = [checkpoints.save(tmp_path / f"c{i}", tensors, kind="test") for i in range(8)]
    digests = {checkpoints.read_meta(p)["weights_sha256"] for p in saved}
    assert len(digests) == 1
