"""The forward models: shapes, variants' inputs, unroll = steps, per-frame feature reuse, gradients,
latents, MC-dropout, determinism, and the paper preset's size."""

from __future__ import annotations

import pytest
import torch

from ppuu import kinematics
from ppuu.models import VARIANTS, ForwardModel, model_config
from ppuu.train.synthetic import NORMALISER, synthetic_batch


def _model(variant, preset="tiny", seed=0, **kw):
    torch.manual_seed(seed)
    return ForwardModel(model_config(preset, variant, **kw), NORMALISER).eval()


@pytest.fixture(scope="module")
def batch():
    return synthetic_batch(3, 20, 4, torch.Generator().manual_seed(1))


def _cond(variant, b):
    if variant == "cfm":
        return {"actions": b.actions}
    if variant == "cfm-km":
        return {"km_states": b.target_states}
    return {"horizon": b.actions.shape[1]}


@pytest.mark.parametrize("variant", VARIANTS)
def test_unroll_shapes_and_ranges(variant, batch):
    m = _model(variant)
    with torch.no_grad():
        r = m.unroll(batch.context_images, batch.context_states, **_cond(variant, batch))
    assert r.images.shape == (3, 4, 3, 117, 24)
    assert float(r.images.min()) >= 0.0 and float(r.images.max()) <= 1.0
    if variant == "dfm-km":
        assert r.states is None
    else:
        assert r.states.shape == (3, 4, 5)
    if variant == "cfm-km":
        # The ego state of CFM-KM is the kinematic model's, never the network's.
        assert torch.equal(r.states, batch.target_states)
    assert r.kl is None


def test_cfm_km_actions_roll_the_kinematic_model(batch):
    m = _model("cfm-km")
    with torch.no_grad():
        by_actions = m.unroll(batch.context_images, batch.context_states, actions=batch.actions)
        by_states = m.unroll(batch.context_images, batch.context_states,
                             km_states=kinematics.rollout(batch.context_states[:, -1], batch.actions))
    assert torch.equal(by_actions.images, by_states.images)
    torch.testing.assert_close(by_actions.states, batch.target_states, atol=1e-4, rtol=0)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("encoding", ["per-frame", "stacked"])
def test_unroll_equals_steps_and_cached_features_equal_recomputed(variant, encoding, batch):
    m = _model(variant, frame_encoding=encoding)
    cond = _cond(variant, batch)
    with torch.no_grad():
        r = m.unroll(batch.context_images, batch.context_states, **cond)
        window = m.window(batch.context_images, batch.context_states)
        for t in range(4):
            c = None
            if variant == "cfm":
                c = batch.actions[:, t]
            elif variant == "cfm-km":
                c = batch.target_states[:, t]
            out = m.step(window, c)
            torch.testing.assert_close(out.image, r.images[:, t], atol=1e-6, rtol=0)
            # A window rebuilt from scratch (re-encoding every frame) gives the same next step as the
            # shifted window whose per-frame features were reused.
            fresh = m.window(out.window.images, out.window.states)
            if encoding == "per-frame":
                torch.testing.assert_close(fresh.features, out.window.features, atol=1e-5, rtol=0)
            window = out.window


def test_gradients_reach_actions_and_km_actions(batch):
    for variant in ("cfm", "cfm-km"):
        m = _model(variant)
        a = batch.actions.clone().requires_grad_(True)
        r = m.unroll(batch.context_images, batch.context_states, actions=a)
        (r.images[:, -1, 1].sum() + (0 if r.states is None else r.states[:, -1, 0].sum())).backward()
        assert a.grad is not None and float(a.grad.abs().sum()) > 0, variant
        # Later actions cannot influence earlier frames: step 0's frame depends on action 0 only.
        a2 = batch.actions.clone().requires_grad_(True)
        r2 = m.unroll(batch.context_images, batch.context_states, actions=a2)
        r2.images[:, 0].sum().backward()
        assert float(a2.grad[:, 1:].abs().sum()) == 0.0
        assert float(a2.grad[:, 0].abs().sum()) > 0.0


def test_variant_inputs_are_checked(batch):
    with pytest.raises(ValueError, match="actions"):
        _model("cfm").unroll(batch.context_images, batch.context_states, horizon=4)
    with pytest.raises(ValueError, match="no actions"):
        _model("dfm-km").unroll(batch.context_images, actions=batch.actions)
    with pytest.raises(ValueError, match="context_states"):
        _model("cfm-km").unroll(batch.context_images, None, km_states=batch.target_states)
    with pytest.raises(ValueError, match="need 20 frames"):
        _model("dfm-km").unroll(batch.context_images[:, :5], horizon=2)
    with pytest.raises(ValueError, match="horizon"):
        _model("dfm-km").unroll(batch.context_images)


def test_latents_prior_zero_posterior(batch):
    m = _model("dfm-km")
    with torch.no_grad():
        zero = m.unroll(batch.context_images, horizon=4)
        zero_t = m.unroll(batch.context_images, horizon=4, z=torch.zeros(3, 4, m.config.nz))
        p1 = m.unroll(batch.context_images, horizon=4, z="prior", generator=torch.Generator().manual_seed(3))
        p2 = m.unroll(batch.context_images, horizon=4, z="prior", generator=torch.Generator().manual_seed(3))
        post = m.unroll(batch.context_images, targets=batch.target_images,
                        generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(zero.images, zero_t.images, atol=1e-6, rtol=0)
    assert torch.equal(p1.images, p2.images)
    assert not torch.equal(p1.images, zero.images)
    assert post.kl.shape == (3, 4) and bool((post.kl >= 0).all())


def test_mc_dropout_switches_only_dropout(batch):
    m = _model("cfm-km")
    kw = dict(km_states=batch.target_states)
    with torch.no_grad():
        a = m.unroll(batch.context_images, batch.context_states, **kw).images
        b = m.unroll(batch.context_images, batch.context_states, **kw).images
        assert torch.equal(a, b)
        with m.mc_dropout():
            torch.manual_seed(0)
            c = m.unroll(batch.context_images, batch.context_states, **kw).images
            d = m.unroll(batch.context_images, batch.context_states, **kw).images
        e = m.unroll(batch.context_images, batch.context_states, **kw).images
    assert not torch.equal(c, d)
    assert torch.equal(a, e)
    assert not m.training


def test_same_seed_same_model_bit_identical(batch):
    a, b = _model("cfm", seed=5), _model("cfm", seed=5)
    with torch.no_grad():
        ra = a.unroll(batch.context_images, batch.context_states, actions=batch.actions)
        rb = b.unroll(batch.context_images, batch.context_states, actions=batch.actions)
    assert torch.equal(ra.images, rb.images) and torch.equal(ra.states, rb.states)


def test_paper_preset_size():
    counts = {v: ForwardModel(model_config("paper", v), NORMALISER).parameter_counts() for v in VARIANTS}
    print({v: round(c["total"] / 1e6, 3) for v, c in counts.items()})
    # The reference's 15.6 M is the coupled model with its state head (CFM).
    assert abs(counts["cfm"]["total"] / 15.6e6 - 1.0) < 0.05
    # CFM-KM drops the state head, DFM-KM also the state and condition MLPs.
    assert counts["cfm-km"]["total"] == counts["cfm"]["total"] - counts["cfm"]["state_head"] \
        - counts["cfm"]["cond_encoder"] + counts["cfm-km"]["cond_encoder"]
    assert counts["dfm-km"]["total"] < counts["cfm-km"]["total"]
    m = ForwardModel(model_config("paper", "cfm"), NORMALISER)
    assert m.encoder.net[0].in_channels == 60 and m.hidden == 256 * 14 * 3


def test_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="variant"):
        model_config("tiny", "dfm")
    with pytest.raises(ValueError, match="preset"):
        model_config("huge", "cfm")
    with pytest.raises(ValueError, match="image_residual"):
        model_config("tiny", "cfm", image_residual="linear")


def test_logit_residual_starts_at_copy_last_frame(batch):
    m = _model("dfm-km", image_residual="logit")
    last_layer = m.decoder.net[-1]
    with torch.no_grad():
        last_layer.weight.zero_()
        last_layer.bias.zero_()
        r = m.unroll(batch.context_images, horizon=2)
    # A zero decoder output copies the last frame (up to the logit clamp of exact 0 / 1 pixels).
    torch.testing.assert_close(r.images[:, 0], batch.context_images[:, -1].clamp(1e-3, 1 - 1e-3),
                               atol=1e-5, rtol=0)
    torch.testing.assert_close(r.images[:, 1], r.images[:, 0], atol=1e-5, rtol=0)


def test_zero_init_inputs_start_without_the_ego_input(batch):
    m = _model("cfm-km", zero_init_inputs=True)
    other = batch.context_states.clone()
    other[..., 4] += 5.0
    with torch.no_grad():
        a = m.unroll(batch.context_images, batch.context_states, km_states=batch.target_states).images
        b = m.unroll(batch.context_images, other, km_states=batch.target_states + 1.0).images
    assert torch.equal(a, b)
    # ... and the ego input still gets a gradient (it is learnt, not cut off).
    m.train()
    r = m.unroll(batch.context_images, batch.context_states, km_states=batch.target_states)
    r.images.mean().backward()
    assert float(m.cond_encoder.net[-1].weight.grad.abs().sum()) > 0
    assert float(m.state_encoder.net[-1].weight.grad.abs().sum()) > 0
