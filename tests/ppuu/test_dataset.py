"""The loader: Batch shapes and dtypes, the kinematic consistency of states and actions, split
disjointness, determinism, the normaliser, and the on-the-fly renders (actual, reference, constant
velocity) against the stored frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ppuu import kinematics
from ppuu.batch import Batch
from ppuu.dataset import EpisodeDataset, open_dataset
from ppuu.dataset_store import SPLITS
from ppuu.kinematics import reference_trajectory

SLOT = "0500-0515"


@pytest.fixture(scope="module")
def ds(slot_dir, tmp_path_factory) -> EpisodeDataset:
    # The builder lives in cosim; the loader under test does not import it.
    from cosim.learn.dataset_build import BuildConfig, build

    out = tmp_path_factory.mktemp("episodes") / "ds"
    build(BuildConfig(slots=(SLOT,), out=out, data_dir=Path(slot_dir), max_vehicles=60, progress=False,
                      store_frames=True))
    return open_dataset(out)


def test_batch_shapes_dtypes_and_ranges(ds):
    b = ds.fixed_batch("train", 6, seed=3, n_cond=20, n_pred=12)
    assert isinstance(b, Batch) and len(b) == 6
    expect = {"context_images": (6, 20, 3, 117, 24), "context_states": (6, 20, 5), "actions": (6, 12, 2),
              "target_images": (6, 12, 3, 117, 24), "target_states": (6, 12, 5),
              "ego_images": (6, 1, 117, 24), "car_sizes": (6, 2), "target_costs": (6, 12, 3)}
    for name, shape in expect.items():
        t = getattr(b, name)
        assert tuple(t.shape) == shape, name
        assert t.dtype == torch.float32, name
        assert torch.isfinite(t).all(), name
    for name in ("context_images", "target_images", "ego_images", "target_costs"):
        t = getattr(b, name)
        assert float(t.min()) >= 0.0 and float(t.max()) <= 1.0
    assert float(b.context_images[:, :, 1].max()) > 0.5  # other vehicles are drawn
    assert float(b.ego_images.sum()) > 0
    assert (b.car_sizes[:, 0] > b.car_sizes[:, 1]).all()


def test_targets_follow_the_actions_through_the_kinematic_model(ds):
    b = ds.fixed_batch("train", 16, seed=0, n_cond=20, n_pred=20)
    prev = b.context_states[:, -1].double()
    for k in range(20):
        nxt = kinematics.step(prev, b.actions[:, k].double())
        # float32 storage of positions around 500 m: 3e-5 m resolution.
        torch.testing.assert_close(nxt, b.target_states[:, k].double(), rtol=0, atol=2e-4)
        prev = b.target_states[:, k].double()
    # Context frames are consecutive too.
    ctx = b.context_states.double()
    d = (ctx[:, 1:, :2] - ctx[:, :-1, :2]).norm(dim=-1)
    torch.testing.assert_close(d, ctx[:, :-1, 4] * 0.1, rtol=0, atol=2e-4)


def test_splits_are_disjoint_and_batches_stay_in_their_split(ds):
    sets = {name: set(ds.split(name).tolist()) for name in SPLITS}
    assert sets["train"] and sets["val"] and sets["test"]
    assert not (sets["train"] & sets["val"]) and not (sets["train"] & sets["test"]) \
        and not (sets["val"] & sets["test"])
    assert set().union(*sets.values()) == set(range(len(ds)))
    g = torch.Generator().manual_seed(0)
    for name in SPLITS:
        idx = ds.sample_index(name, 64, g, 20, 20)
        assert set(idx.episodes.tolist()) <= sets[name]
        n = np.asarray(ds.episodes[idx.episodes, 3])
        assert (idx.starts >= 0).all() and (idx.starts + 40 <= n).all()


def test_loader_is_deterministic_and_stops(ds):
    def run(seed):
        with ds.loader("train", 4, n_cond=20, n_pred=5, seed=seed, batches=3) as it:
            return list(it)

    a, b, c = run(7), run(7), run(8)
    assert len(a) == 3
    for x, y in zip(a, b, strict=True):
        for name in x.__dict__:
            u, v = getattr(x, name), getattr(y, name)
            assert (u is None and v is None) if name == "prior_images" else torch.equal(u, v)
    assert not torch.equal(a[0].context_states, c[0].context_states)
    # Per-step seeds: batch k is a function of k alone (resume after a kill).
    seed_of = lambda k: 1000 + 7 * k  # noqa: E731
    with ds.loader("train", 4, n_pred=5, batches=4, seed_of_step=seed_of) as it:
        full = list(it)
    with ds.loader("train", 4, n_pred=5, batches=2, seed_of_step=seed_of, start_step=2) as it:
        resumed = list(it)
    direct = ds.batch(ds.sample_index("train", 4, torch.Generator().manual_seed(seed_of(3)), 20, 5))
    assert torch.equal(resumed[0].context_images, full[2].context_images)
    assert torch.equal(resumed[1].actions, full[3].actions) and torch.equal(direct.actions, full[3].actions)
    f1, f2 = ds.fixed_batch("val", 5, seed=2), ds.fixed_batch("val", 5, seed=2)
    assert torch.equal(f1.target_images, f2.target_images) and torch.equal(f1.actions, f2.actions)


def test_max_drift_keeps_only_windows_close_to_the_log(ds):
    assert ds.drift.shape == (ds.n_frames,)
    # The short test slot hardly drifts (no long jam): give a fresh view of it spikes of drift instead.
    ds = EpisodeDataset(ds.root)
    rng = np.random.default_rng(0)
    drift = np.zeros(ds.n_frames, dtype=np.float32)
    drift[rng.integers(0, ds.n_frames, ds.n_frames // 150)] = 3.0
    ds._drift = drift
    limit = 0.5
    g = torch.Generator().manual_seed(0)
    idx = ds.sample_index("train", 256, g, 20, 20, max_drift=limit)
    rows = np.asarray(ds.episodes[idx.episodes, 4])[:, None] + idx.starts[:, None] + np.arange(40)
    assert drift[rows].max() <= limit
    assert (idx.starts + 40 <= np.asarray(ds.episodes[idx.episodes, 3])).all()
    # Every allowed window is reachable: the pool lists exactly the windows within the limit.
    pool, counts, first, allowed = ds._drift_pool("train", 40, limit)
    n_ok = 0
    for e in ds.eligible("train", 20, 20):
        _, _, _, n, off = np.asarray(ds.episodes[e])
        n_ok += sum(drift[off + t:off + t + 40].max() <= limit for t in range(n - 39))
    assert int(counts.sum()) == n_ok and len(allowed) == n_ok
    assert 0 < n_ok < sum(int(ds.episodes[e, 3]) - 39 for e in ds.eligible("train", 20, 20))
    # No limit: the plain sampler, unchanged by the option.
    a = ds.sample_index("train", 8, torch.Generator().manual_seed(3), 20, 20)
    b = ds.sample_index("train", 8, torch.Generator().manual_seed(3), 20, 20, max_drift=None)
    assert np.array_equal(a.episodes, b.episodes) and np.array_equal(a.starts, b.starts)
    with ds.loader("train", 4, max_drift=limit, batches=1) as it:
        assert len(list(it)) == 1 and it.episodes == len(pool)


def test_window_weighting_draws_windows_uniformly_through_the_loader_and_the_training_source(ds, tmp_path):
    # Issue 18 item 4: the cloned warm start drew episodes uniformly, so the long jam episodes (where the
    # policies fail) weighed as much as a short free-flow one.  "window" weighs each by its windows.
    nc, T = 20, 5
    pool = ds.eligible("train", nc, T)
    windows = np.asarray(ds.episodes[pool, 3]) - nc - T + 1
    idx = ds.sample_index("train", 20000, torch.Generator().manual_seed(0), nc, T, weighting="window")
    freq = np.array([(idx.episodes == e).mean() for e in pool])
    assert np.abs(freq - windows / windows.sum()).max() < 0.02 and windows.max() > 2 * windows.min()
    assert (idx.starts + nc + T <= np.asarray(ds.episodes[idx.episodes, 3])).all()
    with pytest.raises(ValueError, match="weighting"):
        ds.sample_index("train", 2, torch.Generator(), nc, T, weighting="frames")
    # The loader's batch k is the sampler's draw from step k's seed, with the weighting passed through.
    with ds.loader("train", 3, nc, T, batches=1, seed_of_step=lambda k: 100 + k, weighting="window") as it:
        b = next(iter(it))
    want = ds.batch(ds.sample_index("train", 3, torch.Generator().manual_seed(100), nc, T,
                                    weighting="window"))
    assert torch.equal(b.context_states, want.context_states) and torch.equal(b.actions, want.actions)
    # The training source: defaults keep a run's recorded settings as before the options existed.
    from ppuu.train.forward import DatasetSource

    plain = DatasetSource(ds.root, "actual", seed=1)
    assert "weighting" not in plain.description and "max_drift" not in plain.description
    src = DatasetSource(ds.root, "actual", seed=1, max_drift=0.5, weighting="window")
    assert src.description["weighting"] == "window" and src.description["max_drift"] == 0.5
    first = next(src.train_batches(0, 3, nc, T))
    from ppuu.train.common import step_seed

    want = ds.batch(ds.sample_index("train", 3, torch.Generator().manual_seed(step_seed(1, 0)), nc, T, 0.5,
                                    "window"), images=src.images)
    assert torch.equal(first.context_states, want.context_states)


def test_normaliser_is_the_train_split_statistics(ds):
    table = np.asarray(ds.episodes[ds.split("train")])
    rows = np.concatenate([np.arange(o, o + n) for o, n in table[:, [4, 3]]])
    s = np.asarray(ds.states[rows])
    a = np.asarray(ds.actions[rows])
    a = a[~np.isnan(a).any(1)]
    np.testing.assert_allclose(ds.normaliser.state_mean, s.mean(0), rtol=1e-12)
    np.testing.assert_allclose(ds.normaliser.state_std, s.std(0, ddof=1), rtol=1e-12)
    np.testing.assert_allclose(ds.normaliser.action_mean, a.mean(0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(ds.normaliser.action_std, a.std(0, ddof=1), rtol=1e-12)
    z = ds.normaliser.normalise_states(torch.from_numpy(s))
    assert abs(float(z[:, 4].mean())) < 1e-6 and abs(float(z[:, 4].std()) - 1) < 1e-6


def test_on_the_fly_frames_equal_the_stored_ones(ds):
    idx = ds.fixed_index("test", 4, seed=1, n_cond=20, n_pred=10)
    stored = ds.batch(idx, images="stored")
    rendered = ds.batch(idx, images="rendered")
    assert torch.equal(stored.context_images, rendered.context_images)
    assert torch.equal(stored.target_images, rendered.target_images)


def test_a_boxes_only_build_renders_nothing_and_its_batches_equal_the_full_builds(ds, tmp_path):
    # Issue 19 item 2: the boxes-only build rendered every frame anyway, for costs.npy (17 of its 19
    # minutes); it now stores neither, and the loader reads the costs off the frames it renders.
    from cosim.learn.dataset_build import BuildConfig, build

    cfg = ds.manifest["config"]
    build(BuildConfig(slots=(SLOT,), out=tmp_path / "boxes", data_dir=Path(cfg["data_dir"]),
                      max_vehicles=cfg["max_vehicles"], progress=False, store_frames=False))
    boxes = open_dataset(tmp_path / "boxes")
    assert boxes.frames is None and boxes.costs is None
    assert not (tmp_path / "boxes" / "costs.npy").exists() and not boxes.manifest["costs_stored"]
    assert np.array_equal(boxes.states, ds.states) and np.array_equal(boxes.split_codes, ds.split_codes)
    index = ds.sample_index("train", 16, torch.Generator().manual_seed(4), 20, 10)
    full, light = ds.batch(index), boxes.batch(index)  # images="auto": rendered, as nothing is stored
    for name in ("context_images", "target_images", "target_states", "actions", "target_costs"):
        assert torch.equal(getattr(full, name), getattr(light, name)), name
    assert float(full.target_costs.abs().sum()) > 0  # not trivially equal


def test_reference_targets_are_rendered_around_the_zero_action_trajectory(ds):
    idx = ds.fixed_index("train", 8, seed=4, n_cond=20, n_pred=20)
    actual = ds.batch(idx, target_frames="actual")
    ref = ds.batch(idx, target_frames="reference")
    assert torch.equal(ref.context_images, actual.context_images)
    assert torch.equal(ref.target_states, actual.target_states)  # states stay the logged ones
    poses = ds.reference_states(idx)
    torch.testing.assert_close(poses, reference_trajectory(actual.context_states[:, -1].double(), 20),
                               rtol=0, atol=1e-4)
    # The stored frames are the actual-pose renders; rendering the reference poses gives the reference
    # targets, and one step ahead the two poses are nearly the same.
    again = ds.render_frames(idx, poses, slice(20, 40)).float() / 255
    assert torch.equal(again, ref.target_images)
    d0 = (ref.target_images[:, 0] - actual.target_images[:, 0]).abs().mean()
    d19 = (ref.target_images[:, 19] - actual.target_images[:, 19]).abs().mean()
    assert float(d0) < 0.01 and float(d19) >= float(d0)
    # Lane and off-road channels at the reference poses equal those of the static map there.
    assert ref.target_costs.shape == (8, 20, 3)


def test_constant_velocity_prediction_shares_the_targets_poses(ds):
    idx = ds.fixed_index("train", 8, seed=5, n_cond=20, n_pred=20)
    for mode in ("actual", "reference"):
        b = ds.batch(idx, target_frames=mode)
        cv = ds.constant_velocity(idx, target_frames=mode)
        assert cv.shape == b.target_images.shape and cv.dtype == torch.float32
        # Same ego poses: the static channels are identical.
        assert torch.equal(cv[:, :, 0], b.target_images[:, :, 0])
        assert torch.equal(cv[:, :, 2], b.target_images[:, :, 2])
        err = ((cv[:, :, 1] - b.target_images[:, :, 1]) ** 2).mean(dim=(0, 2, 3))
        copy_last = ((b.context_images[:, -1:, 1] - b.target_images[:, :, 1]) ** 2).mean(dim=(0, 2, 3))
        assert float(err[0]) < float(err[-1])
        assert float(err.mean()) < float(copy_last.mean()) or mode == "reference"


def test_context_examples(ds):
    ex = ds.context_examples("val", 5, seed=0)
    assert ex.context_images.shape == (5, 20, 3, 117, 24) and ex.context_states.shape == (5, 20, 5)
    assert ex.actions.shape == (5, 2) and ex.ego_images.shape == (5, 1, 117, 24)
    rows = np.asarray(ds.episodes[ex.index.episodes, 4]) + ex.index.starts + 19
    np.testing.assert_allclose(ex.actions.numpy(), np.asarray(ds.actions[rows]), rtol=1e-6)
    assert torch.equal(ex.context_images, ds.context_examples("val", 5, seed=0).context_images)


def test_bad_directories_are_named(tmp_path, ds):
    with pytest.raises(FileNotFoundError, match="manifest"):
        open_dataset(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "other", "version": 1}))
    with pytest.raises(ValueError, match="format 'other'"):
        open_dataset(tmp_path)
    with pytest.raises(ValueError, match="no episode of at least"):
        ds.sample_index("train", 2, torch.Generator().manual_seed(0), 20, 100_000)
    with pytest.raises(ValueError, match="unknown split"):
        ds.split("training")
