"""The logged world of dfm-km-pl: frames of the log's other cars at the policy's own poses, the gradient
through the kinematic model only, frame-uniform sampling, and a short training run with the anchor."""

from __future__ import annotations

import csv
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from ppuu.dataset import open_dataset
from ppuu.models.policy import PolicyNet, policy_config
from ppuu.train.logged_world import LoggedWorldSource, frame_uniform_index
from ppuu.train.mpur import logged_unroll, method_cost
from ppuu.train.policy import policy_normaliser
from ppuu.train.policy_config import train_config

SLOT = "0500-0515"


@pytest.fixture(scope="module")
def ds(slot_dir, tmp_path_factory):
    from cosim.learn.dataset_build import BuildConfig, build

    out = tmp_path_factory.mktemp("logged") / "ds"
    build(BuildConfig(slots=(SLOT,), out=out, data_dir=Path(slot_dir), max_vehicles=40, progress=False,
                      store_frames=False))
    return open_dataset(out)


def _policy(ds, seed=0):
    torch.manual_seed(seed)
    fm_like = SimpleNamespace(normaliser=ds.normaliser)
    return PolicyNet(policy_config("tiny"), policy_normaliser(fm_like, train_config("tiny")))


def test_the_logged_world_at_the_logs_own_poses_is_the_log(ds):
    src = LoggedWorldSource(ds, seed=3, max_drift=None)
    g = torch.Generator().manual_seed(5)
    index = src._index("train", 4, g, 20, 6)
    item = src.batch_of(index)
    want = ds.batch(index, images="rendered").target_images  # (4, 6, 3, H, W), ego at the logged states
    for t in range(6):
        got = item.scenes.render(t, item.batch.target_states[:, t])
        torch.testing.assert_close(got, want[:, t], rtol=0, atol=1.5 / 255)
    # The logged actions and states of the T target steps travel with the context.
    assert item.batch.actions.shape == (4, 6, 2) and item.batch.target_states.shape == (4, 6, 5)


def test_frames_follow_the_policys_pose_and_the_gradient_goes_through_the_kinematic_model(ds):
    src = LoggedWorldSource(ds, seed=1, max_drift=None)
    item = src.val_batch(3, 20, 8)
    policy = _policy(ds)
    u = logged_unroll(policy, item.batch, item.scenes, 8)
    assert u.images.shape == (3, 8, 3, 117, 24) and not u.images.requires_grad
    torch.testing.assert_close(u.ref_states, u.states.detach())
    # The frame of step t is the log's frame t seen from the policy's KM state after action t.
    torch.testing.assert_close(u.images[:, 3], item.scenes.render(3, u.states[:, 3]))
    # A pose 2 m to the side sees another frame (the road edge and the cars move in the raster).
    shifted = u.states[:, 3].detach().clone()
    shifted[:, 1] += 2.0
    assert float((item.scenes.render(3, shifted) - u.images[:, 3]).abs().sum()) > 10.0
    cfg = train_config("tiny", n_pred=8, world="logged")
    cost = method_cost("dfm-km-pl", u, item.batch, cfg)["cost"]
    cost.backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0


def test_frame_uniform_sampling_weighs_episodes_by_their_windows(ds):
    nc, T = 20, 10
    pool = ds.eligible("train", nc, T)
    windows = np.asarray(ds.episodes[pool, 3]) - nc - T + 1
    g = torch.Generator().manual_seed(0)
    idx = frame_uniform_index(ds, "train", 20000, g, nc, T, None)
    assert (idx.starts >= 0).all()
    assert (idx.starts <= np.asarray(ds.episodes[idx.episodes, 3]) - nc - T).all()
    freq = np.array([(idx.episodes == e).mean() for e in pool])
    want = windows / windows.sum()
    assert np.abs(freq - want).max() < 0.02
    # Episode-uniform sampling would give every episode the same share: the two differ here.
    assert want.max() > 2 * want.min()


def test_a_logged_world_run_trains_with_the_anchor_and_resumes_bit_for_bit(ds, tmp_path):
    from ppuu.models import ForwardModel
    from ppuu.models.config import model_config
    from ppuu.train.policy import train_policy

    fm = ForwardModel(model_config("tiny", "dfm-km"), ds.normaliser)
    cfg = train_config("tiny", n_pred=4, steps=6, val_every=3, world="logged", anchor_weight=1.0,
                       imitation_steps=2)
    args = dict(seed=2, progress=False)
    pcfg = policy_config("tiny")
    def run(out: str, **kw):
        return train_policy("dfm-km-pl", pcfg, cfg, fm, LoggedWorldSource(ds, seed=2), tmp_path / out, **kw,
                            **args)

    a = run("a")
    run("b", stop_after=3)
    b = run("b")
    assert a.steps == b.steps == 6
    rows = list(csv.DictReader(open(tmp_path / "a" / "log.csv")))
    assert [r["cost"] for r in rows[:2]] == ["nan", "nan"] and all(r["cost"] != "nan" for r in rows[2:])
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")
    assert "anchor" in a.val
    # A model-world source cannot feed a logged-world run.
    from ppuu.train.forward import DatasetSource

    with pytest.raises(ValueError, match="does not match the source"):
        train_policy("dfm-km-pl", pcfg, cfg, fm, DatasetSource(ds.root, "actual"), tmp_path / "c", **args)


def _losses(run: Path) -> list[str]:
    return [r["loss"] for r in csv.DictReader(open(run / "log.csv"))]
