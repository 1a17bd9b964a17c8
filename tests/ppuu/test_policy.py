"""The policy network, its checkpoints and the batched policy controllers (tiny models, synthetic data)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ppuu import checkpoints
from ppuu.batch import with_ego
from ppuu.control.base import takes_checkpoint
from ppuu.control.catalog import CATALOG, make_controller
from ppuu.control.policy import PolicyController, load_check_batch, resolve_fm, save_check_batch
from ppuu.models import ForwardModel, model_config, save_forward_model
from ppuu.models.policy import PolicyNet, load_policy, policy_config, save_policy
from ppuu.observation import Neighbours, Observation
from ppuu.train.synthetic import NORMALISER, synthetic_batch
from ppuu.train.unroll import PolicyWindow


def _policy(preset="tiny", seed=0) -> PolicyNet:
    torch.manual_seed(seed)
    return PolicyNet(policy_config(preset), NORMALISER).eval()


def _frames(n, T=20, seed=0) -> torch.Tensor:
    b = synthetic_batch(n, T, 1, torch.Generator().manual_seed(seed))
    return with_ego(b.context_images, b.ego_images), b.context_states


def test_shapes_and_paper_size():
    pol = _policy()
    frames, states = _frames(3)
    assert pol(frames, states).shape == (3, 2)
    # The reference's DeterministicPolicy (nfeature 256, 80 stacked channels) has 6.54 M parameters.
    paper = PolicyNet(policy_config("paper"), NORMALISER)
    assert paper.parameter_counts()["total"] == pytest.approx(6.54e6, rel=0.01)
    with pytest.raises(ValueError, match="frames"):
        pol(frames[:, :10], states)


def test_act_clamps_to_three_std_then_denormalises():
    pol = _policy()
    with torch.no_grad():
        pol.fc[-1].bias.copy_(torch.tensor([50.0, -50.0]))
        pol.fc[-1].weight.zero_()
    frames, states = _frames(2)
    a = pol.act(frames, states)
    mean, std = NORMALISER.action_mean, NORMALISER.action_std
    assert torch.allclose(a[:, 0], torch.tensor(mean[0] + 3 * std[0]), atol=1e-6)
    assert torch.allclose(a[:, 1], torch.tensor(mean[1] - 3 * std[1]), atol=1e-6)


def test_per_frame_window_equals_the_full_encoding():
    pol = _policy()
    frames, states = _frames(2, T=25)
    win = PolicyWindow(pol, frames[:, :20])
    for t in range(20, 25):
        win.push(frames[:, t])
    full = pol(frames[:, 5:25], states[:, 5:25] if states.shape[1] >= 25 else states[:, -20:])
    inc = pol.from_inputs(win.inputs, states[:, 5:25] if states.shape[1] >= 25 else states[:, -20:])
    assert torch.allclose(full, inc, atol=1e-6)


def test_checkpoint_round_trip_and_refusals(tmp_path):
    pol = _policy(seed=3)
    save_policy(tmp_path / "p", pol, provenance={"method": "cfm-km-pl"})
    back = load_policy(tmp_path / "p")
    frames, states = _frames(2)
    assert torch.equal(pol(frames, states), back(frames, states))
    # A forward model's checkpoint is not a policy.
    fm = ForwardModel(model_config("tiny", "cfm-km"), NORMALISER)
    save_forward_model(tmp_path / "fm", fm)
    with pytest.raises(checkpoints.CheckpointError, match="kind"):
        load_policy(tmp_path / "fm")
    assert resolve_fm(tmp_path / "fm") == tmp_path / "fm.safetensors"
    with pytest.raises(checkpoints.CheckpointError, match="no shipped forward model"):
        resolve_fm(tmp_path / "nothing-here")
    # A policy trained for another method is refused by the controller of this one.
    with pytest.raises(ValueError, match="cfm-km-pl policy"):
        PolicyController("cfm-pl", tmp_path / "p")


def _obs(frames: torch.Tensor, states: torch.Tensor, ids=()) -> Observation:
    n = frames.shape[0]
    nb = Neighbours(np.zeros((n, 0, 2)), np.zeros((n, 0, 2)), np.zeros((n, 0)), np.zeros((n, 0)),
                    np.zeros((n, 0)), np.zeros((n, 0), dtype=bool))
    u8 = (frames * 255).round().to(torch.uint8).numpy()
    return Observation(u8, states.numpy().astype(np.float32), np.full(n, 4.5), np.full(n, 1.8), np.zeros(n),
                       np.tile([1.0, 0.0], (n, 1)), nb, ids=tuple(ids))


def test_controller_cache_matches_the_uncached_policy(tmp_path):
    pol = _policy(seed=1)
    save_policy(tmp_path / "p", pol, provenance={"method": "dfm-km-pl"})
    ctl = make_controller("dfm-km-pl", checkpoint=str(tmp_path / "p"))
    frames, states = _frames(3, T=26, seed=2)
    frames = (frames * 255).round() / 255  # what a uint8 observation holds
    ids = ("a", "b", "c")
    ctl.reset(ids)
    for k in range(6):
        sl = slice(k, k + 20)
        if k == 3:  # agent "b" starts over: its window is re-encoded in full
            ctl.reset(["b"])
        order = [2, 0, 1] if k == 4 else [0, 1, 2]  # rows may come in any order: state follows the ids
        obs = _obs(frames[order, sl], states[order, -20:], [ids[i] for i in order])
        got = ctl.act(obs)
        want = pol.act(frames[order, sl], states[order, -20:]).double().numpy()
        np.testing.assert_array_equal(got, want)  # bit for bit: the cache changes no float
    # 3 full windows, then one new frame per agent and step, and b's second full window.
    assert ctl.encoded_frames == 3 * 20 + 5 * 3 - 1 + 20
    # A window that does not continue the cached one (another episode under the same id) is re-encoded.
    before = ctl.encoded_frames
    ctl.act(_obs(frames[:, 0:20].flip(0), states[:, -20:], ids))
    assert ctl.encoded_frames - before == 3 * 20


def test_shipped_cache_is_bit_identical_to_the_uncached_pass_as_agents_come_and_go():
    """The shipped cpu-preset policy's feature cache over 45 steps (the store wraps twice) of 24-30
    agents (the batched convolution path of >= 16): agents leave and enter (freed rows reused), come in
    another order, are reset, return after a step away, continue a window that does not match; windows
    are strided ring-buffer views or copies.  Every step's actions equal the from-scratch forward pass
    on the same windows bit for bit, and only the agents whose window does not continue are encoded in
    full."""
    ctl = make_controller("cfm-km-pl")
    pol = ctl.policy
    steps, n_all = 45, 32
    data = synthetic_batch(n_all, 20, steps, torch.Generator().manual_seed(11))
    frames = with_ego(torch.cat([data.context_images, data.target_images], 1), data.ego_images)
    u8 = (frames * 255).round().to(torch.uint8).numpy()  # (32, 65, 4, 117, 24)
    states = torch.cat([data.context_states, data.target_states], 1)
    present = list(range(24))
    for t in range(steps):
        if t == 5:  # three leave, four enter (the freed rows are reused)
            present = [i for i in present if i not in (2, 7, 11)] + [24, 25, 26, 27]
        if t == 9:
            present = present[::-1]
        if t == 13:
            ctl.reset(["agent4"])
        if t == 17:  # agent 3 misses a step, comes back at 18: its window is encoded in full
            present = [i for i in present if i != 3]
        if t == 18:
            present = present + [3, 28, 29]
        rows = np.array(present)
        if t % 3 == 0 and rows.tolist() == sorted(rows.tolist()) and rows.tolist() == list(range(len(rows))):
            win = u8[: len(rows), t:t + 20]  # a strided view, as the co-simulation's ring buffers give
        else:
            win = u8[rows, t:t + 20]
        ids = [f"agent{i}" for i in rows]
        if t == 30:  # two agents swap ids for a step: neither window continues its cached one
            ids[0], ids[1] = ids[1], ids[0]
        st = states[rows, t:t + 20]
        before = ctl.encoded_frames
        obs = _obs(torch.zeros(len(rows), 1, 1, 1, 1), st, ids)
        got = ctl.act(dataclasses.replace(obs, rasters=win if t % 2 == 0 else np.ascontiguousarray(win)))
        want = pol.act(torch.from_numpy(np.ascontiguousarray(win)).float() / 255.0, st).double().numpy()
        np.testing.assert_array_equal(got, want, err_msg=f"step {t}")
        full = {0: 24, 5: 4, 13: 1, 18: 3, 30: 2, 31: 2}.get(t, 0)  # 31: the ids swap back
        assert ctl.encoded_frames - before == full * 20 + (len(rows) - full), t


def test_registered_with_checkpoints():
    for name in ("cfm-pl", "cfm-km-pl", "dfm-km-pl", "cfm-km-mpc"):
        assert name in CATALOG and takes_checkpoint(CATALOG[name].factory)


def test_check_batch_round_trip(tmp_path):
    class FakeDataset:
        root = "synthetic"

        def context_examples(self, split, n, seed):
            b = synthetic_batch(n, 20, 1, torch.Generator().manual_seed(seed))
            from types import SimpleNamespace

            return SimpleNamespace(context_images=(b.context_images * 255).round() / 255,
                                   ego_images=b.ego_images, context_states=b.context_states,
                                   car_sizes=b.car_sizes, actions=b.actions[:, 0])

    p = save_check_batch(FakeDataset(), tmp_path / "check.safetensors", n=3, seed=4)
    batch = load_check_batch(p)
    ref = FakeDataset().context_examples("val", 3, 4)
    assert torch.allclose(batch.context_images, ref.context_images, atol=1e-7)
    assert torch.equal(batch.context_states, ref.context_states) and len(batch) == 3


def test_stacked_controller_reads_ring_views_exactly_and_channels_last_is_close(tmp_path):
    """A stacked (paper-layout) policy's controller: the actions of a strided ring-buffer view equal
    the plain forward pass bit for bit (the reused float buffer changes nothing); the opt-in
    channels-last layout differs only at float-rounding level."""
    torch.manual_seed(3)
    pol = PolicyNet(policy_config("tiny", frame_encoding="stacked"), NORMALISER).eval()
    save_policy(tmp_path / "s", pol, provenance={"method": "cfm-km-pl"})
    frames, states = _frames(3, T=20, seed=4)
    u8 = (frames * 255).round().to(torch.uint8).numpy()
    ring = np.concatenate([u8, u8], axis=1)  # 2 x CONTEXT slots, as the co-simulation's ring buffers
    view = ring[:, 5:25]
    assert not view.flags["C_CONTIGUOUS"]
    obs = _obs(torch.from_numpy(np.ascontiguousarray(view)).float() / 255, states, ("a", "b", "c"))
    obs = Observation(view, obs.states, obs.length, obs.width, obs.lane_offset, obs.lane_heading,
                      obs.neighbours, ids=obs.ids)
    ctl = PolicyController("cfm-km-pl", tmp_path / "s")
    want = pol.act(torch.from_numpy(np.ascontiguousarray(view)).float() / 255.0, states).double().numpy()
    np.testing.assert_array_equal(ctl.act(obs), want)
    np.testing.assert_array_equal(ctl.act(obs), want)  # the buffer, reused
    assert ctl.encoded_frames == 2 * 3 * 20  # nothing to cache: every window in full, every step
    fast = PolicyController("cfm-km-pl", tmp_path / "s", channels_last=True)
    assert fast.channels_last
    np.testing.assert_allclose(fast.act(obs), want, atol=1e-5)
    assert not PolicyController("dfm-km-pl", "", channels_last=True).channels_last  # per-frame: ignored
