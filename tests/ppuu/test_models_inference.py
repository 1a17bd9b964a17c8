"""The forward model's inference loop (`ForwardModel._unroll_inference`, taken by `unroll` without autograd
and with every module in eval mode) gives the bits of the step-by-step loop that training uses."""

from __future__ import annotations

import pytest
import torch

from ppuu.models import ASSETS, ForwardModel, load_forward_model, model_config
from ppuu.train.synthetic import NORMALISER, synthetic_batch


def _tiny(variant: str, **overrides) -> ForwardModel:
    torch.manual_seed(0)
    return ForwardModel(model_config("tiny", variant, **overrides), NORMALISER).eval()


def _conditions(fm: ForwardModel, batch, T: int) -> dict:
    v = fm.config.variant
    return {"cfm": {"actions": batch.actions[:, :T]}, "cfm-km": {"km_states": batch.target_states[:, :T]},
            "dfm-km": {"horizon": T}}[v]


def _both(fm: ForwardModel, batch, T: int, z="zero"):
    args = (batch.context_images, batch.context_states)
    with torch.no_grad():
        fast = fm.unroll(*args, z=z, **_conditions(fm, batch, T))
    with torch.enable_grad():  # autograd on: the step-by-step loop
        ref = fm.unroll(*args, z=z, **_conditions(fm, batch, T))
    return fast, ref


def _assert_same(fast, ref):
    assert torch.equal(fast.images, ref.images.detach())
    assert (fast.states is None) == (ref.states is None)
    if ref.states is not None:
        assert torch.equal(fast.states, ref.states.detach())
    assert fast.kl is None and ref.kl is None


@pytest.mark.parametrize("variant", ["cfm", "cfm-km", "dfm-km"])
@pytest.mark.parametrize("encoding,residual", [("per-frame", "logit"), ("stacked", "sigmoid")])
def test_inference_loop_is_bit_identical(variant, encoding, residual):
    fm = _tiny(variant, frame_encoding=encoding, image_residual=residual)
    batch = synthetic_batch(3, fm.config.n_cond, 5, torch.Generator().manual_seed(1))
    _assert_same(*_both(fm, batch, 5))
    # More context frames than n_cond: the window is a strided view of the caller's tensor.
    longer = synthetic_batch(3, fm.config.n_cond + 2, 5, torch.Generator().manual_seed(4))
    _assert_same(*_both(fm, longer, 5))
    z = torch.randn(3, 5, fm.config.nz, generator=torch.Generator().manual_seed(2))
    _assert_same(*_both(fm, batch, 5, z=z))


@pytest.mark.parametrize("name", ["cfm-cpu", "cfm-km-cpu", "dfm-km-cpu"])
def test_shipped_models_inference_loop_is_bit_identical(name):
    torch.set_num_threads(1)
    fm = load_forward_model(ASSETS / f"{name}.safetensors")
    for b in (1, 2):
        batch = synthetic_batch(b, fm.config.n_cond, 6, torch.Generator().manual_seed(b))
        _assert_same(*_both(fm, batch, 6))


def test_dropout_in_train_mode_takes_the_step_loop():
    """MC dropout (dropout layers on at inference) must sample: the loop that calls them."""
    fm = _tiny("dfm-km", dropout=0.5)
    batch = synthetic_batch(2, fm.config.n_cond, 4, torch.Generator().manual_seed(3))
    with torch.no_grad(), fm.mc_dropout():
        torch.manual_seed(0)
        a = fm.unroll(batch.context_images, horizon=4).images
        torch.manual_seed(1)
        b = fm.unroll(batch.context_images, horizon=4).images
    assert not torch.equal(a, b)
