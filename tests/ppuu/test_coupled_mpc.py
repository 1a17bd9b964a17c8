"""CFM-KM MPC (ppuu.control.cfm_km_mpc) and the zero-action forward-model predictor, on tiny random models."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from ppuu import kinematics
from ppuu.control.catalog import make_controller
from ppuu.control.cfm_km_mpc import CfmKmMpc, CfmKmMpcConfig
from ppuu.control.dfm_km_mpc import DfmKmMpcController
from ppuu.control.predictors import ZeroActionPredictor
from ppuu.models import ForwardModel, model_config, save_forward_model
from ppuu.observation import Neighbours, Observation
from ppuu.train.synthetic import NORMALISER, synthetic_batch


def _fm(variant="cfm-km", seed=0, dtype=torch.float32) -> ForwardModel:
    torch.manual_seed(seed)
    return ForwardModel(model_config("tiny", variant), NORMALISER).to(dtype).eval()


def _batch(n=2, seed=0, dtype=torch.float32):
    b = synthetic_batch(n, 20, 1, torch.Generator().manual_seed(seed))
    return (b.context_images.to(dtype), b.context_states.to(dtype), b.car_sizes[:, 0].to(dtype),
            b.car_sizes[:, 1].to(dtype))


def test_defaults_are_the_papers():
    c = CfmKmMpcConfig()
    assert (c.iterations, c.lr, c.horizon) == (11, 0.31, 20)
    assert (c.proximity_weight, c.lane_weight, c.offroad_weight) == (1.0, 0.32, 0.32)
    with pytest.raises(ValueError, match="cfm-km"):
        CfmKmMpc(_fm("dfm-km"))


def test_gradient_matches_finite_differences():
    fm = _fm(dtype=torch.float64)
    mpc = CfmKmMpc(fm, CfmKmMpcConfig(horizon=4))
    imgs, states, lengths, widths = _batch(1, dtype=torch.float64)
    z = (torch.randn(1, 4, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.5)
    z.requires_grad_(True)
    J, _ = mpc.objective(z, imgs, states, lengths, widths)
    (g,) = torch.autograd.grad(J.sum(), z)
    eps = 1e-7
    for idx in [(0, 0, 0), (0, 1, 1), (0, 3, 0)]:
        zp, zm = z.detach().clone(), z.detach().clone()
        zp[idx] += eps
        zm[idx] -= eps
        fd = (mpc.objective(zp, imgs, states, lengths, widths)[0] - mpc.objective(zm, imgs, states, lengths,
                                                                                  widths)[0]) / (2 * eps)
        assert float(g[idx]) == pytest.approx(float(fd), rel=1e-3, abs=1e-10)  # kinks: max, leaky relu
    assert float(g.abs().max()) > 0


def test_descent_lowers_the_cost_and_zero_iterations_keep_zero_action():
    fm = _fm(dtype=torch.float64)
    imgs, states, lengths, widths = _batch(2, dtype=torch.float64)
    none = CfmKmMpc(fm, CfmKmMpcConfig(iterations=0)).plan(imgs, states, lengths, widths)
    assert torch.allclose(none.first, torch.zeros(2, 2, dtype=torch.float64), atol=1e-12)
    # Without the clip the gradients of a random model are tiny: a large step shows the descent.
    cfg = CfmKmMpcConfig(iterations=3, lr=2e4, grad_clip=float("inf"), action_clip=1e6)
    res = CfmKmMpc(fm, cfg).plan(imgs, states, lengths, widths)
    assert res.costs[1] < res.costs[0] and res.costs[2] < res.costs[1], res.costs


def test_agents_are_planned_independently():
    fm = _fm()
    imgs, states, lengths, widths = _batch(3, seed=4)
    cfg = CfmKmMpcConfig(iterations=2, horizon=5, lr=1e3)
    both = CfmKmMpc(fm, cfg).plan(imgs, states, lengths, widths)
    one = CfmKmMpc(fm, cfg).plan(imgs[1:2], states[1:2], lengths[1:2], widths[1:2])
    assert torch.allclose(both.actions[1:2], one.actions, atol=1e-6)


def _obs(n=2, seed=0) -> Observation:
    imgs, states, lengths, widths = _batch(n, seed)
    frames = torch.cat([imgs, torch.zeros(n, 20, 1, 117, 24)], dim=2)
    nb = Neighbours(np.zeros((n, 0, 2)), np.zeros((n, 0, 2)), np.zeros((n, 0)), np.zeros((n, 0)),
                    np.zeros((n, 0)), np.zeros((n, 0), dtype=bool))
    return Observation((frames * 255).round().to(torch.uint8).numpy(), states.numpy(), lengths.numpy(),
                       widths.numpy(), np.zeros(n), np.tile([1.0, 0.0], (n, 1)), nb)


def test_controller_from_a_checkpoint(tmp_path):
    save_forward_model(tmp_path / "fm", _fm())
    ctl = make_controller("cfm-km-mpc", checkpoint=str(tmp_path / "fm"),
                          config=replace(CfmKmMpcConfig(), iterations=2, horizon=4))
    a = ctl.act(_obs())
    assert a.shape == (2, 2) and np.isfinite(a).all() and ctl.calls == 1


@pytest.mark.parametrize("variant", ["cfm-km", "dfm-km"])
def test_zero_action_predictor(variant):
    fm = _fm(variant)
    obs = _obs()
    ref, frames = ZeroActionPredictor(fm).predict(obs, 6)
    states = torch.from_numpy(obs.states)
    assert torch.allclose(ref, kinematics.rollout(states[:, -1], torch.zeros(2, 6, 2)))
    imgs = torch.from_numpy(obs.rasters[:, :, :3]).float() / 255
    want = fm.unroll(imgs, states, km_states=ref) if variant == "cfm-km" else fm.unroll(imgs, horizon=6)
    assert torch.allclose(frames, want.images.detach())
    # It drives ppuu.control.dfm_km_mpc's controller.
    ctl = DfmKmMpcController(ZeroActionPredictor(fm))
    assert ctl.act(obs).shape == (2, 2)
