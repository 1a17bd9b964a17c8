"""The learned DFM-KM predictor in DFM-KM MPC: `--predictor dfm-km@CHECKPOINT`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ppuu.checkpoints import CheckpointError
from ppuu.control.dfm_km_mpc import DfmKmMpcController, make_dfm_km_mpc
from ppuu.control.predictors import LearnedDfmKmPredictor, learned_predictor, resolve
from ppuu.kinematics import reference_trajectory
from ppuu.models import ForwardModel, model_config, save_forward_model
from ppuu.observation import Neighbours, Observation
from ppuu.static_map import straight_road
from ppuu.train.synthetic import NORMALISER, synthetic_batch


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    m = ForwardModel(model_config("tiny", "dfm-km"), NORMALISER)
    return save_forward_model(tmp_path_factory.mktemp("fm") / "dfm", m).with_suffix(".safetensors")


def _obs():
    b = synthetic_batch(1, 20, 1, torch.Generator().manual_seed(2))
    u8 = (b.context_images * 255 + 0.5).to(torch.uint8).numpy()
    rasters = np.concatenate([u8, np.zeros((1, 20, 1, 117, 24), np.uint8)], axis=2)
    nb = Neighbours(np.zeros((1, 0, 2)), np.zeros((1, 0, 2)), np.zeros((1, 0)), np.zeros((1, 0)),
                    np.zeros((1, 0)), np.zeros((1, 0), dtype=bool))
    return Observation(rasters, b.context_states.numpy(), np.array([4.5]), np.array([1.8]), np.zeros(1),
                       np.array([[1.0, 0.0]]), nb)


def test_predictor_unrolls_the_model_on_the_reference_poses(checkpoint):
    pred = learned_predictor(f"dfm-km@{checkpoint}")
    obs = _obs()
    ref, frames = pred.predict(obs, 6)
    assert frames.shape == (1, 6, 3, 117, 24) and frames.dtype == torch.float32
    torch.testing.assert_close(ref, reference_trajectory(torch.from_numpy(obs.state).double(), 6))
    images = torch.from_numpy(obs.rasters[:, :, :3]).float() / 255
    with torch.no_grad():
        direct = pred.model.unroll(images, horizon=6).images
    assert torch.equal(frames, direct)
    # The model is loaded once per process (same object for the same file).
    assert learned_predictor(f"dfm-km@{checkpoint}").model is pred.model


def test_dfm_km_mpc_runs_on_the_learned_predictor(checkpoint):
    road = straight_road(lanes=3, x_range=(-50.0, 400.0))
    ctrl = make_dfm_km_mpc(road, f"dfm-km@{checkpoint.with_suffix('')}")
    assert isinstance(ctrl, DfmKmMpcController) and isinstance(ctrl.predictor, LearnedDfmKmPredictor)
    assert not ctrl.requirements.needs_oracle
    ctrl.reset(1)
    a = ctrl.act(_obs())
    assert a.shape == (1, 2) and np.isfinite(a).all()


def test_bad_predictor_names(tmp_path, checkpoint):
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        resolve(f"dfm-km@{tmp_path}/missing")
    with pytest.raises(CheckpointError, match="no shipped forward model 'nope'"):
        resolve("dfm-km@nope")
    with pytest.raises(CheckpointError, match="expected dfm-km@CHECKPOINT"):
        resolve("dfm-km@")
    torch.manual_seed(0)
    cfm = save_forward_model(tmp_path / "cfm", ForwardModel(model_config("tiny", "cfm"), NORMALISER))
    with pytest.raises(ValueError, match="needs a dfm-km forward model"):
        learned_predictor(f"dfm-km@{cfm}")
    from ppuu.control.predictors import canonical

    with pytest.raises(CheckpointError, match="is a cfm model; the predictor needs a dfm-km one"):
        canonical(f"dfm-km@{cfm}")
    with pytest.raises(ValueError, match="dfm-km@CHECKPOINT"):
        make_dfm_km_mpc(straight_road(lanes=3, x_range=(-50.0, 400.0)), "learned")


def test_canonical_name_carries_the_weights_hash(tmp_path):
    from ppuu.control.predictors import canonical

    torch.manual_seed(0)
    path = save_forward_model(tmp_path / "d", ForwardModel(model_config("tiny", "dfm-km"), NORMALISER))
    stem = path.with_suffix("")
    name = canonical(f"dfm-km@{stem}")
    assert name.startswith(f"dfm-km@{stem}#") and len(name.split("#")[1]) == 12
    assert canonical(name) == name
    assert learned_predictor(name).label == name
    torch.manual_seed(1)
    save_forward_model(stem, ForwardModel(model_config("tiny", "dfm-km"), NORMALISER))  # retrained
    with pytest.raises(CheckpointError, match="retrained or replaced"):
        learned_predictor(name)


def test_map_variant_renders_the_static_channels_from_the_map(checkpoint):
    from ppuu.control.predictors import ConstantVelocityPredictor
    from ppuu.raster_spec import CH_LANES, CH_OFFROAD, CH_VEHICLES

    road = straight_road(lanes=3, x_range=(-50.0, 400.0))
    obs = _obs()
    plain = learned_predictor(f"dfm-km@{checkpoint}").predict(obs, 5)[1]
    ctrl = make_dfm_km_mpc(road, f"dfm-km+map@{checkpoint}")
    ref, frames = ctrl.predictor.predict(obs, 5)
    _, cv = ConstantVelocityPredictor(road).predict(obs, 5)  # the same renderer, no other vehicles
    assert torch.equal(frames[:, :, CH_VEHICLES], plain[:, :, CH_VEHICLES])
    torch.testing.assert_close(frames[:, :, CH_LANES], cv[:, :, CH_LANES])
    torch.testing.assert_close(frames[:, :, CH_OFFROAD], cv[:, :, CH_OFFROAD])
    with pytest.raises(ValueError, match="static map"):
        learned_predictor(f"dfm-km+map@{checkpoint}")
