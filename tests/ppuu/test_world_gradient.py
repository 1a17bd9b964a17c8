"""The action gradient of each world against the truth (ppuu.train.world_gradient, ppuu.train.gradient_truth),
and the warped world (ppuu.train.warped_world): the warp's geometry, the truth against finite differences
of re-rendered frames, the bar of issue 18 (cosine > 0.5 or labelled lane-keeping-only) on the shipped cpu
models."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from ppuu import kinematics
from ppuu.costs import ppuu_cost
from ppuu.dataset import open_dataset
from ppuu.models.policy import PolicyNet, policy_config
from ppuu.raster_spec import DEFAULT_SPEC
from ppuu.train import gradient_truth as gt
from ppuu.train import world_gradient as wg
from ppuu.train.mpur import method_cost
from ppuu.train.policy import policy_normaliser
from ppuu.train.policy_config import train_config
from ppuu.train.warped_world import (
    ReferenceFrames,
    logged_reference,
    reference_poses,
    warp_to_pose,
    warped_unroll,
)

SLOT = "0500-0515"
P = DEFAULT_SPEC.pixel


@pytest.fixture(scope="module")
def ds(slot_dir, tmp_path_factory):
    from cosim.learn.dataset_build import BuildConfig, build

    out = tmp_path_factory.mktemp("world-gradient") / "ds"
    build(BuildConfig(slots=(SLOT,), out=out, data_dir=Path(slot_dir), max_vehicles=40, progress=False,
                      store_frames=False))
    return open_dataset(out)


@pytest.fixture(scope="module")
def probe(ds):
    # The recording's val split holds 3 episodes; its train split gives a handful of samples with a car
    # under PPUU's proximity mask (the models never saw this recording either way).
    return gt.make_probe(ds, 16, 15, seed=0, split="train")


@pytest.fixture(scope="module")
def table(probe):
    return wg.gradient_table(wg.load_worlds(probe, wg.SHIPPED_MODELS))


def _pose(x=100.0, y=10.0, angle=0.0, v=12.0):
    return torch.tensor([[x, y, math.cos(angle), math.sin(angle), v]], dtype=torch.float64)


def test_the_warp_is_the_identity_at_the_reference_and_shifts_by_whole_pixels():
    g = torch.Generator().manual_seed(0)
    frames = torch.rand(1, 3, DEFAULT_SPEC.rows, DEFAULT_SPEC.cols, generator=g, dtype=torch.float64)
    ref, L = _pose(angle=0.3), torch.tensor([4.5], dtype=torch.float64)
    torch.testing.assert_close(warp_to_pose(frames, ref, ref, L), frames, rtol=0, atol=1e-9)
    u = ref[0, 2:4]
    ahead = ref.clone()
    ahead[0, :2] += P * u  # one pixel forward: row i now shows what row i - 1 showed
    out = warp_to_pose(frames, ref, ahead, L)
    torch.testing.assert_close(out[..., 1:, :], frames[..., :-1, :], rtol=0, atol=1e-9)
    # Above the reference raster: no car known (zeros); the road repeats the border row.
    assert float(out[0, 1, 0].abs().max()) < 1e-9
    torch.testing.assert_close(out[0, 0, 0], frames[0, 0, 0], rtol=0, atol=1e-9)
    left = ref.clone()
    left[0, :2] += P * torch.stack([-u[1], u[0]])  # one pixel to the left: column j shows column j - 1
    out = warp_to_pose(frames, ref, left, L)
    torch.testing.assert_close(out[..., 1:], frames[..., :-1], rtol=0, atol=1e-9)


def test_the_warp_is_differentiable_in_the_ego_pose():
    g = torch.Generator().manual_seed(1)
    frames = torch.rand(2, 3, DEFAULT_SPEC.rows, DEFAULT_SPEC.cols, generator=g, dtype=torch.float64)
    ref = torch.cat([_pose(angle=0.1), _pose(x=50.0, angle=-0.2)])
    L = torch.tensor([4.5, 5.0], dtype=torch.float64)
    # Off the pixel grid (bilinear interpolation has kinks at the pixel centres).
    moved = ref + torch.tensor([[0.37, -0.21, 0, 0, 0], [-0.83, 0.12, 0, 0, 0]], dtype=torch.float64)
    xy = moved[:, :2].clone().requires_grad_(True)

    def f(p):
        return warp_to_pose(frames, ref, torch.cat([p, moved[:, 2:]], 1), L).sum(dim=(1, 2, 3))

    assert torch.autograd.gradcheck(f, (xy,), eps=1e-6, atol=1e-5)


def test_warped_logged_frames_are_the_frames_rendered_at_the_pose(probe):
    T = probe.horizon
    world = logged_reference(probe.scenes, probe.batch, T)
    ref = world.ref_states.to(torch.float64)
    # Whole pixels ahead and to the left: the renderer's own frame, exactly (to the uint8 step of the
    # reference frames).
    n = torch.stack([-ref[..., 3], ref[..., 2]], -1)
    moved = ref.clone()
    moved[..., :2] += 2 * P * ref[..., 2:4] + P * n
    warped = world.all(moved).to(torch.float64)
    truth = gt.render_logged(probe.scenes, moved).to(torch.float64)
    inner = (slice(None), slice(None), slice(None), slice(2, None), slice(None, -1))  # inside the reference
    torch.testing.assert_close(warped[inner], truth[inner], rtol=0, atol=0.6 / 255)
    # The poses of braking at 1 m/s^2 and turning left at 0.05 rad/s: up to ~1 m behind and aside and
    # 0.07 rad rotated.  Bilinear resampling blurs the anti-aliased frame (a one-pixel lane line moved
    # by half a pixel spreads over three), so compare what it conserves over the part of the frame the
    # reference raster covers: each channel's mass, where the cars are, and the proximity cost.
    act = torch.tensor([-1.0, 0.05], dtype=torch.float64).expand(len(probe), T, 2)
    s = kinematics.rollout(probe.batch.context_states[:, -1].to(torch.float64), act)
    assert float((s[:, -1, :2] - ref[:, -1, :2]).norm(dim=-1).max()) > 1.0
    warped = world.all(s).to(torch.float64)
    truth = gt.render_logged(probe.scenes, s).to(torch.float64)
    ones = ReferenceFrames(torch.ones_like(world.frames), world.ref_states, world.lengths, "ones")
    covered = (ones.all(s)[:, :, 1:2] > 1 - 1e-6).to(torch.float64)  # (B, T, 1, H, W)
    mw, mt = (warped * covered).sum(dim=(-2, -1)), (truth * covered).sum(dim=(-2, -1))  # (B, T, 3)
    for ch in (0, 1):
        assert float(mt[..., ch].sum()) > 100 and abs(float(mw[..., ch].sum() / mt[..., ch].sum()) - 1) < 0.03
    fwd, left = DEFAULT_SPEC.pixel_offsets(dtype=torch.float64)
    cars = mt[..., 1] > 5.0  # frames with a few cars' worth of mass inside
    assert int(cars.sum()) > 10

    def centre(x, axis, offsets):
        w = (x * covered)[:, :, 1]
        return (w.sum(axis) * offsets).sum(-1) / w.sum(dim=(-2, -1))

    # [m]: where the cars are, to a fraction of a 0.617 m pixel (cars cut by the covered region's edge
    # 36 m ahead or behind move the forward centre of a frame by up to ~0.3 m).
    assert float((centre(warped, -2, left) - centre(truth, -2, left))[cars].abs().max()) < 0.1
    assert float((centre(warped, -1, fwd) - centre(truth, -1, fwd))[cars].abs().median()) < 0.1
    sz = probe.batch.car_sizes.to(torch.float64)
    pw = ppuu_cost(warped, sz[:, 0:1], sz[:, 1:2], s[..., 4])["proximity"]
    pt = ppuu_cost(truth, sz[:, 0:1], sz[:, 1:2], s[..., 4])["proximity"]
    assert float(pt.max()) > 0.05 and float((pw - pt).abs().max()) < 0.02


def test_the_placed_proximity_at_the_render_pose_is_ppuus(probe):
    s = gt.km_states(probe, probe.actions_n)
    frames = gt.render_logged(probe.scenes, s).to(torch.float64)
    sizes = probe.batch.car_sizes.to(torch.float64)
    want = ppuu_cost(frames, sizes[:, 0:1], sizes[:, 1:2], s[..., 4])["proximity"]
    got = gt.placed_ppuu_proximity(frames, s, s, sizes[:, 0:1], sizes[:, 1:2], s[..., 4])
    torch.testing.assert_close(got, want, rtol=0, atol=1e-9)
    assert float(want.max()) > 0.1  # a car under the mask


@pytest.mark.parametrize("kind", gt.TRUTH_KINDS)
def test_the_truth_gradient_matches_finite_differences_of_re_rendered_frames(probe, kind):
    fd = gt.finite_difference_check(probe, kind, samples=6)
    assert fd["nonzero"] >= 3
    # Over every sample and direction (the truth's own, braking, turning left): the slope of the cost of
    # frames really re-rendered at the perturbed poses is the gradient's.
    assert fd["cosine"] > {"km": 0.98, "ppuu": 0.95}[kind]
    # PPUU's max sits on one pixel of the re-rendered frame, so its slope is measured more coarsely.
    for direction in ("gradient", "brake"):
        assert fd["directions"][direction]["relative_error_median"] < {"km": 0.2, "ppuu": 0.35}[kind]
    # The gradient's own direction is a descent direction of the re-rendered cost.
    assert all(n > 0 for n in fd["directions"]["gradient"]["numeric"])


def test_the_check_reports_nothing_to_check_where_no_truth_gradient_is_non_zero(probe, monkeypatch):
    monkeypatch.setattr(gt, "MIN_TRUTH_NORM", float("inf"))  # every sample's gradient counts as zero
    fd = gt.finite_difference_check(probe, "km", samples=6)
    assert fd["nonzero"] == 0 and fd["directions"] == {} and math.isnan(fd["cosine"])


def test_every_world_a_policy_trains_through_passes_or_is_labelled_lane_keeping_only(table):
    assert list(table["worlds"]) == list(wg.WORLDS)
    assert table["truth"]["ppuu"]["nonzero"] >= 4 and table["truth"]["km"]["nonzero"] >= 12
    for name, row in table["worlds"].items():
        spec = wg.WORLDS[name]
        assert row["nonzero"] == table["truth"][spec.cost]["nonzero"]
        measured = not row["cosine_mean"] > wg.COSINE_BAR
        assert row["lane_keeping_only"] == measured
        assert ("lane keeping only" in spec.label) == spec.lane_keeping_only
        # Issue 18's bar: the world passes here too, or its variant is labelled lane-keeping-only ...
        assert not measured or spec.lane_keeping_only, (name, row["cosine_mean"])
        # ... and where the val-split measurement is clear of the bar, this recording agrees with it.
        if abs(spec.measured_cosine - wg.COSINE_BAR) > wg.CLEAR_MARGIN:
            assert measured == spec.lane_keeping_only, (name, row["cosine_mean"])
    # The upper bounds: a perfect decoupled prediction, warped or with the masks placed on it.
    assert table["worlds"]["warped-logged"]["cosine_mean"] > 0.8
    assert table["worlds"]["logged-reference"]["cosine_mean"] > 0.95
    # The shipped CFM / CFM-KM hardly respond to the ego's action: a few per cent of the true gradient.
    for name in ("cfm", "cfm-km"):
        assert table["worlds"][name]["ratio_median"] < 0.1


def test_the_labels_follow_the_recorded_measurements():
    for spec in wg.WORLDS.values():
        assert spec.lane_keeping_only == (spec.measured_cosine <= wg.COSINE_BAR)
    # The paper's coupled methods through the shipped models are lane-keeping-only; the logged worlds
    # and the DFM-KM's decoupled path are not.
    assert {n for n, s in wg.WORLDS.items() if s.lane_keeping_only} == {"cfm", "cfm-km", "warped-dfm-km"}


def test_a_policy_unrolled_in_the_warped_world_learns_through_the_warp(probe):
    torch.manual_seed(0)
    policy = PolicyNet(policy_config("tiny"),
                       policy_normaliser(SimpleNamespace(normaliser=probe.scenes.dataset.normaliser),
                                         train_config("tiny")))
    T = 6
    world = logged_reference(probe.scenes, probe.batch, T)
    u = warped_unroll(policy, probe.batch, world, T)
    assert u.images.shape == (len(probe), T, 3, 117, 24) and u.images.requires_grad and u.ref_states is None
    torch.testing.assert_close(u.images[:, 3], world.at(3, u.states[:, 3]).to(torch.float32))
    cfg = train_config("tiny", n_pred=T)
    cost = method_cost("cfm-km-pl", u, probe.batch, cfg)["cost"]
    cost.backward()
    first = [p.grad.clone() for p in policy.parameters()]
    assert sum(float(g.abs().sum()) for g in first) > 0
    # Bit for bit again.
    policy.zero_grad()
    u2 = warped_unroll(policy, probe.batch, logged_reference(probe.scenes, probe.batch, T), T)
    method_cost("cfm-km-pl", u2, probe.batch, cfg)["cost"].backward()
    assert all(torch.equal(a, p.grad) for a, p in zip(first, policy.parameters(), strict=True))


def test_reference_poses_are_the_dfm_km_pls():
    last = _pose(v=20.0).to(torch.float32)
    ctx = last[:, None].expand(1, 20, 5)
    torch.testing.assert_close(reference_poses(ctx, 5), kinematics.rollout(last, torch.zeros(1, 5, 2)))


def test_a_probe_at_a_policys_actions_and_the_command_line(ds, tmp_path, capsys):
    torch.manual_seed(1)
    policy = PolicyNet(policy_config("tiny"),
                       policy_normaliser(SimpleNamespace(normaliser=ds.normaliser), train_config("tiny")))
    probe = gt.make_probe(ds, 3, 5, seed=2, policy=policy, split="train")
    logged = gt.make_probe(ds, 3, 5, seed=2, split="train")
    assert probe.source == "policy" and probe.actions_n.shape == (3, 5, 2)
    # The same samples, other actions: the policy's executed ones (clamped to +-3 std).
    torch.testing.assert_close(probe.batch.context_states, logged.batch.context_states)
    assert not torch.equal(probe.actions_n, logged.actions_n)
    assert float(probe.actions_n.abs().max()) < 3 + 1e-5
    out = tmp_path / "table.json"
    assert wg.main(["--data", str(ds.root), "--samples", "4", "--horizon", "5", "--fd-samples", "2",
                    "--json", str(out)]) == 0
    assert capsys.readouterr().out == out.read_text()
    table = json.loads(out.read_text())
    assert list(table["worlds"]) == list(wg.WORLDS) and set(table["finite_differences"]) == {"ppuu", "km"}
