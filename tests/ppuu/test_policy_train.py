"""Policy learning (ppuu.train.policy): the three methods on tiny random forward models, synthetic data."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

from ppuu.models import ForwardModel, load_forward_model, model_config, save_forward_model
from ppuu.models.policy import PolicyNet, load_policy, policy_config
from ppuu.train.forward import SyntheticSource
from ppuu.train.mpur import (
    clip_penalty,
    dropout_variances,
    estimate_uncertainty_stats,
    policy_unroll,
    uncertainty_cost,
)
from ppuu.train.policy import train_policy
from ppuu.train.policy_config import FM_VARIANT, train_config
from ppuu.train.synthetic import NORMALISER, synthetic_batch


@pytest.fixture(scope="module")
def fms(tmp_path_factory):
    d = tmp_path_factory.mktemp("fms")
    out = {}
    for v in ("cfm", "cfm-km", "dfm-km"):
        torch.manual_seed(0)
        save_forward_model(d / v, ForwardModel(model_config("tiny", v), NORMALISER))
        out[v] = load_forward_model(d / v)
    return out


@pytest.mark.parametrize("method", ["cfm-pl", "cfm-km-pl", "dfm-km-pl"])
def test_training_writes_checkpoints_logs_and_resumes_bit_for_bit(method, fms, tmp_path):
    fm = fms[FM_VARIANT[method]]
    cfg = train_config("tiny", steps=8, val_every=4)
    pcfg = policy_config("tiny")
    full = train_policy(method, pcfg, cfg, fm, SyntheticSource(3), tmp_path / "full", seed=5, progress=False,
                        provenance={"fm": {"name": "tiny"}})
    assert full.steps == 8 and full.model_path.exists()
    rows = list(csv.DictReader(open(tmp_path / "full" / "log.csv")))
    assert [int(r["step"]) for r in rows] == list(range(8))
    assert all(float(r["grad_norm"]) > 0 for r in rows)
    # The lr drops by 10 after 70 % of the steps.
    assert float(rows[0]["lr"]) == pytest.approx(cfg.lr)
    assert float(rows[-1]["lr"]) == pytest.approx(cfg.lr / 10)
    meta = json.loads((tmp_path / "full" / "model.json").read_text())
    assert meta["provenance"]["val"]["cost"] == pytest.approx(full.val["cost"])
    # Killed after 3 steps (at a checkpoint), resumed: the same weights as the uninterrupted run.
    part = tmp_path / "part"
    train_policy(method, pcfg, cfg, fm, SyntheticSource(3), part, seed=5, progress=False, stop_after=3,
                 provenance={"fm": {"name": "tiny"}})
    res = train_policy(method, pcfg, cfg, fm, SyntheticSource(3), part, seed=5, progress=False,
                       provenance={"fm": {"name": "tiny"}})
    a, b = load_policy(full.model_path).state_dict(), load_policy(res.model_path).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [r["loss"] for r in csv.DictReader(open(part / "log.csv"))] == [r["loss"] for r in rows]
    # Other settings in the same directory are refused.
    with pytest.raises(ValueError, match="other settings"):
        train_policy(method, pcfg, replace(cfg, lr=0.5), fm, SyntheticSource(3), part, seed=5, progress=False,
                     provenance={"fm": {"name": "tiny"}})


def test_wrong_forward_model_is_refused(fms, tmp_path):
    with pytest.raises(ValueError, match="cfm-km forward model"):
        train_policy("cfm-km-pl", policy_config("tiny"), train_config("tiny"), fms["cfm"], SyntheticSource(0),
                     tmp_path, progress=False)


def test_dfm_km_frames_do_not_depend_on_the_policy_and_gradients_reach_it(fms):
    fm = fms["dfm-km"]
    batch = synthetic_batch(2, 20, 5, torch.Generator().manual_seed(1))
    torch.manual_seed(1)
    p1 = PolicyNet(policy_config("tiny"), NORMALISER)
    torch.manual_seed(2)
    p2 = PolicyNet(policy_config("tiny"), NORMALISER)
    u1 = policy_unroll("dfm-km-pl", p1, fm, batch, 5, None)
    u2 = policy_unroll("dfm-km-pl", p2, fm, batch, 5, None)
    assert torch.equal(u1.images, u2.images) and not u1.images.requires_grad
    assert not torch.allclose(u1.states, u2.states)
    # The states come from the kinematic model under the policy's own actions.
    from ppuu import kinematics

    assert torch.allclose(u1.states, kinematics.rollout(batch.context_states[:, -1], u1.actions), atol=1e-4)
    u1.states[..., 0].sum().backward()
    assert p1.fc[-1].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in fm.parameters())


def test_the_unroll_executes_the_clamped_action_and_the_penalty_pulls_back(fms):
    batch = synthetic_batch(2, 20, 3, torch.Generator().manual_seed(1))
    torch.manual_seed(0)
    pol = PolicyNet(policy_config("tiny"), NORMALISER)
    with torch.no_grad():
        pol.fc[-1].bias.copy_(torch.tensor([40.0, 0.0]))
    u = policy_unroll("dfm-km-pl", pol, fms["dfm-km"], batch, 3, None)
    mean, std = NORMALISER.action_mean[0], NORMALISER.action_std[0]
    assert torch.allclose(u.actions[..., 0], torch.full((2, 3), mean + 3 * std), atol=1e-5)
    pen = clip_penalty(u)
    assert float(pen.detach()) > 100
    pen.backward()
    assert float(pol.fc[-1].bias.grad[0]) > 0  # descent lowers the raw output


def test_cfm_km_unroll_feeds_the_km_states_to_the_model(fms):
    fm = fms["cfm-km"]
    batch = synthetic_batch(2, 20, 4, torch.Generator().manual_seed(2))
    torch.manual_seed(0)
    pol = PolicyNet(policy_config("tiny"), NORMALISER)
    u = policy_unroll("cfm-km-pl", pol, fm, batch, 4, None)
    from ppuu import kinematics

    km = kinematics.rollout(batch.context_states[:, -1], u.actions)
    assert torch.allclose(u.states, km, atol=1e-4)
    r = fm.unroll(batch.context_images, batch.context_states, km_states=u.states)
    assert torch.allclose(r.images, u.images, atol=1e-6)


def test_uncertainty_regulariser(fms):
    fm = fms["cfm"]
    cfg = train_config("tiny", n_models=3)
    batch = synthetic_batch(2, 20, cfg.n_pred, torch.Generator().manual_seed(3))
    torch.manual_seed(0)
    var = dropout_variances("cfm-pl", fm, batch, batch.actions, None, 3, cfg)
    assert set(var) == {"images", "costs", "states"} and all(v.shape == (2, cfg.n_pred) for v in var.values())
    assert var["images"].min() > 0  # dropout 0.1 makes the samples differ
    # Without dropout the samples agree: zero variance.
    fm0 = ForwardModel(replace(fm.config, dropout=0.0), NORMALISER)
    fm0.load_state_dict(fm.state_dict())
    var0 = dropout_variances("cfm-pl", fm0.eval(), batch, batch.actions, None, 3, cfg)
    assert all(float(v.detach().abs().max()) == 0.0 for v in var0.values())
    # The hinge on z-scored variances: relu((v - mu)/sd - 0.5).
    stats = {"images": torch.tensor([[1.0, 1.0], [2.0, 2.0]])}
    u = uncertainty_cost({"images": torch.tensor([[5.0, 1.0]])}, stats, 0.5)
    assert float(u) == pytest.approx((1.5 + 0.0) / 2)
    st = estimate_uncertainty_stats("cfm-pl", fm, [batch], cfg)
    assert st["images"].shape == (2, cfg.n_pred) and bool((st["images"][1] >= 0).all())


class OracleWorld(torch.nn.Module):
    """A DFM-KM stand-in that predicts the true reference-centred future of a known batch."""

    def __init__(self, batch):
        super().__init__()
        self.config = SimpleNamespace(variant="dfm-km", nz=4)
        self.normaliser = NORMALISER
        self.batch = batch

    def unroll(self, context_images, horizon, z="zero"):
        assert torch.equal(context_images, self.batch.context_images[: len(context_images)])
        return SimpleNamespace(images=self.batch.target_images[: len(context_images), :horizon])


def test_dfm_km_policy_learns_on_a_fixed_batch(tmp_path):
    # One synthetic batch every step, the world model exact: the C^km of the policy's unroll must fall.
    cfg = train_config("tiny", steps=40, val_every=40, n_pred=8, lr=1e-2, batch_size=4, val_samples=4)
    src = SyntheticSource(1, target_frames="reference", overfit=True)
    world = OracleWorld(src.train_batch(0, 4, 20, 8))
    res = train_policy("dfm-km-pl", policy_config("tiny"), cfg, world, src, tmp_path, seed=0, progress=False)
    costs = [float(r["cost"]) for r in csv.DictReader(open(tmp_path / "log.csv"))]
    assert sum(costs[-5:]) / 5 < 0.97 * sum(costs[:5]) / 5, costs
    assert res.steps == 40 and res.val["cost"] < costs[0]


def test_imitation_warm_start_fits_the_logged_actions_then_hands_over_to_mpur(fms, tmp_path):
    # One synthetic batch every step: the behaviour-cloning loss on its logged actions must fall, and the
    # steps after the warm start are MPUR steps (the cost terms are logged again).
    cfg = train_config("tiny", steps=30, val_every=30, lr=1e-2, imitation_steps=25)
    src = SyntheticSource(1, overfit=True)
    train_policy("cfm-km-pl", policy_config("tiny"), cfg, fms["cfm-km"], src, tmp_path, seed=0,
                 progress=False)
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    bc = [float(r["loss"]) for r in rows[:25]]
    assert all(r["cost"] == "nan" for r in rows[:25]) and all(r["cost"] != "nan" for r in rows[25:])
    assert sum(bc[-5:]) / 5 < 0.5 * sum(bc[:5]) / 5, bc
    with pytest.raises(ValueError, match="imitation_steps"):
        train_config("tiny", imitation_steps=-1)


def test_the_callback_sees_every_validation_and_the_final_one_and_its_metrics_are_kept(fms, tmp_path):
    calls = []

    def callback(step, policy, final):
        calls.append((step, final, policy.training))
        return {"closed_loop_success": 0.5} if final else {}

    cfg = train_config("tiny", steps=8, val_every=4)
    res = train_policy("dfm-km-pl", policy_config("tiny"), cfg, fms["dfm-km"], SyntheticSource(3), tmp_path,
                       seed=1, progress=False, callback=callback)
    assert [(s, f) for s, f, _ in calls] == [(4, False), (8, True)]
    assert res.val["closed_loop_success"] == 0.5
    meta = json.loads((tmp_path / "model.json").read_text())
    assert meta["provenance"]["val"]["closed_loop_success"] == 0.5
    extra = [json.loads(r["extra"]) for r in csv.DictReader(open(tmp_path / "val.csv"))]
    assert extra[-1]["closed_loop_success"] == 0.5 and "closed_loop_success" not in extra[0]
