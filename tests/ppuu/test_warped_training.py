"""CFM-KM PL trained through the warped worlds (ppuu.train.policy, ppuu.train.warped_world): a tiny run
through each trains and resumes bit for bit, the gradient reaches the policy through the warp, and the
combinations that make no sense are refused in one line."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from ppuu.models import ForwardModel, load_forward_model, model_config, save_forward_model
from ppuu.models.policy import PolicyNet, load_policy, policy_config
from ppuu.train.forward import SyntheticSource
from ppuu.train.mpur import method_cost, policy_unroll
from ppuu.train.policy import policy_normaliser, train_policy
from ppuu.train.policy_config import train_config
from ppuu.train.synthetic import NORMALISER, synthetic_batch

SLOT = "0500-0515"


@pytest.fixture(scope="module")
def fms(tmp_path_factory):
    d = tmp_path_factory.mktemp("fms")
    out = {}
    for v in ("cfm-km", "dfm-km"):
        torch.manual_seed(0)
        save_forward_model(d / v, ForwardModel(model_config("tiny", v), NORMALISER))
        out[v] = d / v
    return out


@pytest.fixture(scope="module")
def ds(slot_dir, tmp_path_factory):
    from cosim.learn.dataset_build import BuildConfig, build
    from ppuu.dataset import open_dataset

    out = tmp_path_factory.mktemp("warped") / "ds"
    build(BuildConfig(slots=(SLOT,), out=out, data_dir=Path(slot_dir), max_vehicles=40, progress=False,
                      store_frames=False))
    return open_dataset(out)


def _rows(run: Path) -> list[dict]:
    return list(csv.DictReader(open(run / "log.csv")))


def _check_trains_and_resumes(run, tmp_path: Path, init_weights: dict) -> None:
    """run(name, **kw) trains 6 steps into tmp_path / name; checks training and a bit-for-bit resume."""
    a = run("a")
    run("b", stop_after=3)
    b = run("b")
    assert a.steps == b.steps == 6
    rows = _rows(tmp_path / "a")
    assert all(torch.isfinite(torch.tensor(float(r["loss"]))) for r in rows)
    assert all(float(r["grad_norm"]) > 0 for r in rows)
    # No regulariser in a warped world: its column stays 0.
    assert all(float(r["uncertainty"]) == 0 for r in rows)
    wa, wb = load_policy(a.model_path).state_dict(), load_policy(b.model_path).state_dict()
    assert any(not torch.equal(wa[k], init_weights[k]) for k in wa)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert [r["loss"] for r in rows] == [r["loss"] for r in _rows(tmp_path / "b")]


def _init_weights(pcfg, fm, cfg, seed: int) -> dict:
    """The weights train_policy starts from (it seeds step_seed(seed, -1) before building the policy)."""
    from ppuu.train.common import step_seed

    torch.manual_seed(step_seed(seed, -1))
    return PolicyNet(pcfg, policy_normaliser(fm, cfg)).state_dict()


def test_a_warped_dfm_km_run_trains_and_resumes_bit_for_bit(fms, tmp_path):
    fm = load_forward_model(fms["dfm-km"])
    cfg = train_config("tiny", steps=6, val_every=3, world="warped-dfm-km")
    pcfg = policy_config("tiny")

    def run(out: str, **kw):
        return train_policy("cfm-km-pl", pcfg, cfg, fm, SyntheticSource(3), tmp_path / out, seed=5,
                            progress=False, provenance={"fm": {"name": "tiny-dfm-km"}}, **kw)

    _check_trains_and_resumes(run, tmp_path, _init_weights(pcfg, fm, cfg, 5))
    meta = json.loads((tmp_path / "a" / "model.json").read_text())
    assert meta["provenance"]["run"]["train"]["world"] == "warped-dfm-km"


def test_a_warped_logged_run_trains_and_resumes_bit_for_bit(ds, tmp_path):
    from ppuu.train.logged_world import LoggedWorldSource

    # The forward model only lends its normaliser (the policy's statistics) in the warped log.
    fm = ForwardModel(model_config("tiny", "cfm-km"), ds.normaliser)
    cfg = train_config("tiny", n_pred=4, steps=6, val_every=3, world="warped-logged")
    pcfg = policy_config("tiny")

    def run(out: str, **kw):
        return train_policy("cfm-km-pl", pcfg, cfg, fm, LoggedWorldSource(ds, seed=2), tmp_path / out,
                            seed=2, progress=False, **kw)

    _check_trains_and_resumes(run, tmp_path, _init_weights(pcfg, fm, cfg, 2))
    # A model-world source cannot feed a logged world.
    from ppuu.train.forward import DatasetSource

    with pytest.raises(ValueError, match="does not match the source"):
        train_policy("cfm-km-pl", pcfg, cfg, fm, DatasetSource(ds.root, "actual"), tmp_path / "c", seed=2,
                     progress=False)


def test_the_gradient_reaches_the_policy_through_the_warp(fms):
    fm = load_forward_model(fms["dfm-km"]).eval()
    cfg = train_config("tiny", n_pred=4, world="warped-dfm-km")
    torch.manual_seed(1)
    policy = PolicyNet(policy_config("tiny"), policy_normaliser(fm, cfg))
    batch = synthetic_batch(2, 20, cfg.n_pred, torch.Generator().manual_seed(4))
    u = policy_unroll("cfm-km-pl", policy, fm, batch, cfg.n_pred, None, world="warped-dfm-km")
    assert u.images.shape == (2, cfg.n_pred, 3, 117, 24) and u.ref_states is None
    # The frames are the warp of the policy's KM states: they depend on its parameters (a DFM-KM frame
    # would not: it is predicted under no_grad).
    g = torch.autograd.grad(u.images.sum(), list(policy.parameters()), retain_graph=True, allow_unused=True)
    assert sum(float(x.abs().sum()) for x in g if x is not None) > 0
    method_cost("cfm-km-pl", u, batch, cfg)["cost"].backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert grads and all(bool(torch.isfinite(x).all()) for x in grads)
    assert sum(float(x.abs().sum()) for x in grads) > 0


@pytest.mark.parametrize("method, world, variant, message", [
    ("dfm-km-pl", "warped-dfm-km", "dfm-km", "the warped-dfm-km world trains cfm-km-pl only, not dfm-km-pl"),
    ("cfm-pl", "warped-logged", "cfm-km", "the warped-logged world trains cfm-km-pl only, not cfm-pl"),
    ("cfm-km-pl", "logged", "cfm-km", "the logged world trains dfm-km-pl only, not cfm-km-pl"),
    ("cfm-km-pl", "warped-dfm-km", "cfm-km", "cfm-km-pl learns through a dfm-km forward model in the "
                                             "warped-dfm-km world, got a cfm-km one"),
])
def test_a_refused_combination_is_one_line(fms, tmp_path, method, world, variant, message):
    fm = load_forward_model(fms[variant])
    cfg = train_config("tiny", world=world)
    with pytest.raises(ValueError) as exc:
        train_policy(method, policy_config("tiny"), cfg, fm, SyntheticSource(3), tmp_path / "r",
                     progress=False)
    assert str(exc.value) == message and "\n" not in str(exc.value)
    assert not (tmp_path / "r").exists()


def test_the_command_line_trains_through_the_warped_dfm_km_and_refuses_a_wrong_model(fms, tmp_path, capsys,
                                                                                    load_script):
    base = ["--method", "cfm-km-pl", "--preset", "tiny", "--synthetic", "--steps", "2", "--val-every", "1",
            "--quiet"]
    out = tmp_path / "run"
    assert load_script("train_policy").main(base + ["--fm", str(fms["dfm-km"]), "--world", "warped-dfm-km",
                                                    "--out", str(out)]) == 0
    prov = json.loads((out / "model.json").read_text())["provenance"]
    assert prov["run"]["train"]["world"] == "warped-dfm-km" and prov["fm"]["variant"] == "dfm-km"
    capsys.readouterr()
    for extra, message in (
            (["--fm", str(fms["cfm-km"]), "--world", "warped-dfm-km"],
             "needs a dfm-km forward model with --world warped-dfm-km, this one is cfm-km"),
            (["--fm", str(fms["cfm-km"]), "--world", "warped-logged"], "--world warped-logged: needs --data"),
            (["--fm", str(fms["dfm-km"]), "--world", "warped-dfm-km", "--method", "dfm-km-pl"],
             "--world warped-dfm-km: the warped-dfm-km world trains cfm-km-pl only, not dfm-km-pl")):
        assert load_script("train_policy").main(base + extra + ["--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("error: ") and message in err[-1]
        assert not (tmp_path / "bad" / "model.json").exists()
