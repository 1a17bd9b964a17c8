"""The shipped policy checkpoints (ppuu/assets/policy): each loads and reproduces the metric recorded at
training time on the shipped check batch, through the shipped forward model it was trained with - so a
shipped file can never silently be a random initialisation or be paired with another forward model."""

from __future__ import annotations

import pytest
import torch

from ppuu import checkpoints
from ppuu.control.catalog import names
from ppuu.control.policy import CHECK_BATCH, load_check_batch
from ppuu.models import load_forward_model, shipped_checkpoint
from ppuu.models.policy import ASSETS, load_policy, shipped_policy
from ppuu.train.policy import check_metrics
from ppuu.train.policy_config import FM_VARIANT, PolicyTrainConfig

METHODS = names("policy")

SEEDS = (1, 2, 3)
SHIPPED = [(m, m, SEEDS) for m in METHODS] + [("dfm-km-pl", "dfm-km-pl-logged", SEEDS),
                                               ("cfm-km-pl", "cfm-km-pl-warped", SEEDS)]
"""(method, checkpoint stem, seeds): ASSETS/STEM-cpu-sSEED; dfm-km-pl-logged: DFM-KM PL trained against the
logged world (ppuu.train.logged_world, shipped by `i80-cosim campaign --ship`); cfm-km-pl-warped: CFM-KM PL
trained through the log's frames warped to its KM pose (`--world warped-logged`)."""
CASES = [(m, stem, s) for m, stem, seeds in SHIPPED for s in seeds]


def _shipped(stem: str, seed: int):
    return ASSETS / f"{stem}-cpu-s{seed}.safetensors"


@pytest.fixture(scope="module")
def check_batch():
    return load_check_batch(CHECK_BATCH)


@pytest.mark.parametrize(("method", "stem", "seed"), CASES)
def test_shipped_policy_reproduces_its_recorded_metric(method, stem, seed, check_batch):
    path = _shipped(stem, seed)
    if stem == method:
        assert path == shipped_policy(method, seed)
    meta = checkpoints.read_meta(path, kind="policy")
    prov = meta["provenance"]
    assert prov["method"] == method and prov["seed"] == seed and prov["preset"] == "cpu"
    assert prov["steps"] > 0 and prov["training_seconds"] > 0 and "command" in prov
    fm_path = shipped_checkpoint(prov["fm"]["name"])
    assert checkpoints.read_meta(fm_path)["weights_sha256"] == prov["fm"]["weights_sha256"], \
        "the shipped forward model is not the one this policy was trained through"
    fm = load_forward_model(fm_path)
    assert fm.config.variant == FM_VARIANT[method]
    cfg = PolicyTrainConfig.from_dict(prov["run"]["train"])
    old = torch.get_num_threads()
    torch.set_num_threads(prov["check"]["threads"])  # the recorded metric's thread count
    try:
        got = check_metrics(method, load_policy(path), fm, check_batch, cfg)
    finally:
        torch.set_num_threads(old)
    rec = prov["check"]
    assert got["cost"] == pytest.approx(rec["cost"], rel=1e-4, abs=1e-6)
    for k in ("proximity", "lane", "offroad"):
        assert got[k] == pytest.approx(rec[k], rel=1e-3, abs=1e-6)
    assert torch.allclose(torch.tensor(got["first_actions"]), torch.tensor(rec["first_actions"]), atol=1e-5)


def test_the_seeds_differ():
    # Three seeds of one method are three trainings, not one file thrice.
    for _, stem, seeds in SHIPPED:
        shas = {checkpoints.read_meta(_shipped(stem, s))["weights_sha256"] for s in seeds}
        assert len(shas) == len(seeds)


def test_the_check_batch_has_its_provenance_beside_it():
    import hashlib
    import json

    info = json.loads(CHECK_BATCH.with_suffix(".json").read_text())
    assert info["file_sha256"] == hashlib.sha256(CHECK_BATCH.read_bytes()).hexdigest()
    assert (info["split"], info["n"]) == ("val", len(load_check_batch()))
