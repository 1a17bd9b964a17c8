"""DFM-KM with prior 'constant-velocity' (ForwardModelConfig.prior, beyond the paper): the untrained model
predicts its prior frames, both unroll paths agree, the trainer feeds it the dataset's constant-velocity
frames and logs that baseline, and the MPC predictor renders the same prior at the reference poses."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from ppuu.models import ForwardModel, model_config
from ppuu.models.forward import LOGIT_EPS
from ppuu.train.synthetic import NORMALISER

SLOT = "0500-0515"


def _model(prior="constant-velocity", seed=0) -> ForwardModel:
    torch.manual_seed(seed)
    cfg = dataclasses.replace(model_config("tiny", "dfm-km"), prior=prior, image_residual="logit")
    return ForwardModel(cfg, NORMALISER)


def _inputs(b=2, T=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.rand((b, 20, 3, 117, 24), generator=g)
    priors = (torch.rand((b, T, 3, 117, 24), generator=g) > 0.8).float()
    return ctx, priors


def test_config_takes_the_prior_for_dfm_km_only_and_keeps_old_dicts():
    with pytest.raises(ValueError, match="dfm-km only"):
        dataclasses.replace(model_config("tiny", "cfm-km"), prior="constant-velocity")
    with pytest.raises(ValueError, match="prior"):
        dataclasses.replace(model_config("tiny", "dfm-km"), prior="oracle")
    with pytest.raises(ValueError, match="logit"):
        dataclasses.replace(model_config("tiny", "dfm-km"), prior="constant-velocity",
                            image_residual="sigmoid")
    assert "prior" not in model_config("tiny", "dfm-km").to_dict()  # as checkpoints before the field
    cfg = dataclasses.replace(model_config("tiny", "dfm-km"), prior="constant-velocity",
                              image_residual="logit")
    assert cfg.to_dict()["prior"] == "constant-velocity" and cfg.uses_priors
    assert type(cfg).from_dict(cfg.to_dict()) == cfg


def test_the_untrained_model_predicts_its_prior_and_both_unroll_paths_agree():
    model = _model().eval()
    ctx, priors = _inputs()
    with torch.no_grad():
        fast = model.unroll(ctx, horizon=4, priors=priors).images  # the inference loop
    with torch.enable_grad():
        slow = model.unroll(ctx, horizon=4, priors=priors).images  # T calls of `step`
    assert torch.equal(fast, slow.detach())
    # A zero correction: sigmoid(logit(p)) = p, clamped by the logit's eps.
    assert torch.allclose(fast, priors.clamp(LOGIT_EPS, 1 - LOGIT_EPS), atol=1e-6)
    # Another prior gives another prediction: the frames come from the prior, not the context.
    with torch.no_grad():
        other = model.unroll(ctx, horizon=4, priors=1.0 - priors).images
    assert (other - fast).abs().max() > 0.9


def test_priors_are_required_and_refused_where_they_do_not_belong():
    ctx, priors = _inputs()
    with pytest.raises(ValueError, match="prior frames"):
        _model().unroll(ctx, horizon=4)
    with pytest.raises(ValueError, match="prior frames"):
        _model().unroll(ctx, horizon=4, priors=priors[:, :3])
    with pytest.raises(ValueError, match="takes no prior frames"):
        _model(prior="last").unroll(ctx, horizon=4, priors=priors)


@pytest.fixture(scope="module")
def ds_dir(slot_dir, tmp_path_factory) -> Path:
    from cosim.learn.dataset_build import BuildConfig, build

    out = tmp_path_factory.mktemp("prior") / "ds"
    build(BuildConfig(slots=(SLOT,), out=out, data_dir=Path(slot_dir), max_vehicles=40, progress=False,
                      store_frames=False))
    return out


def test_training_feeds_the_constant_velocity_frames_and_logs_that_baseline(ds_dir, tmp_path):
    from cosim.cli import train_forward_model

    torch.set_num_threads(1)
    out = tmp_path / "run"
    args = ["--model", "dfm-km", "--preset", "tiny", "--data", str(ds_dir), "--out", str(out), "--quiet",
            "--steps", "4", "--prior", "constant-velocity", "--deterministic-only"]
    assert train_forward_model.main(args) == 0
    with open(out / "val.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert "prior_vehicle_mse" in rows[0]
    final = rows[-1]
    assert float(final["prior_vehicle_mse"]) > 0
    from ppuu.models import load_forward_model

    model = load_forward_model(out / "model")
    assert model.config.prior == "constant-velocity"


def test_the_untrained_model_is_constant_velocity_on_the_dataset(ds_dir):
    from ppuu.dataset import open_dataset
    from ppuu.train.forward import evaluate

    ds = open_dataset(ds_dir)
    batch = ds.fixed_batch("val", 6, 0, 20, 5, target_frames="reference", priors=True)
    index = ds.fixed_index("val", 6, 0, 20, 5)
    assert torch.equal(batch.prior_images, ds.constant_velocity(index, "reference"))
    assert ds.fixed_batch("val", 6, 0, 20, 5, target_frames="reference").prior_images is None
    m = evaluate(_model(), batch)
    # The prediction is the prior up to the logit's clamp of exact 0 / 1 pixels (1e-3).
    assert m["vehicle_mse_mean"] == pytest.approx(m["prior_vehicle_mse_mean"], abs=2e-6)
    assert m["prior_vehicle_mse_mean"] < m["copy_last_vehicle_mse_mean"]


def test_the_predictor_corrects_the_constant_velocity_frames(world):
    """At the reference poses of an observation the untrained model returns the constant-velocity
    predictor's frames (in bytes, as the training data have them)."""
    from ppuu.control.predictors import ConstantVelocityPredictor, LearnedDfmKmPredictor

    obs = _observation(world)
    sm = world.static_map
    with pytest.raises(ValueError, match="static map"):
        LearnedDfmKmPredictor(_model())
    ref, frames = LearnedDfmKmPredictor(_model(), prior_map=sm).predict(obs, 6)
    ref_cv, cv = ConstantVelocityPredictor(sm).predict(obs, 6)
    assert torch.equal(ref, ref_cv)
    want = torch.floor(cv.float() * 255 + 0.5) / 255
    assert torch.allclose(frames, want.clamp(LOGIT_EPS, 1 - LOGIT_EPS), atol=1e-6)
    assert float(want[:, :, 1].sum()) > 0  # there are cars in view


def _observation(world):
    """The ego's observation a few steps into a replay episode of the test slot."""
    from cosim.runtime.episode import Episode, EpisodeConfig
    from cosim.runtime.keys import episode_key
    from cosim.runtime.specs import ControllerSpec, parse_traffic

    ids = world.episode_vehicles(SLOT)
    vid = int(ids[len(ids) // 2])
    start = int(world.log(SLOT).track(vid).frames[0])
    key = episode_key(world, SLOT, vid, start, ControllerSpec("idm"), parse_traffic("replay"))
    gen = Episode(world, key, None, EpisodeConfig(max_steps=10)).steps()
    obs = next(gen)
    for _ in range(3):
        obs = gen.send(np.zeros((1, 2)))
    gen.close()
    return obs
