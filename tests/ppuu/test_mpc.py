import math

import pytest
import torch

from ppuu import kinematics
from ppuu.bench.mpc import _bench_scene, bench_mpc, bench_mpc_vs_cfm
from ppuu.costs import KM_TERMS, KmCostConfig
from ppuu.mpc import DfmKmMpc, DfmKmMpcConfig, SparseKmObjective
from ppuu.raster_spec import CH_LANES, CH_OFFROAD, CH_VEHICLES, DEFAULT_SPEC

T = 30
L, W = 4.5, 1.8
LANE = 3.7
FWD, LEFT = DEFAULT_SPEC.pixel_offsets(dtype=torch.float64)


def _road(v, lane_y=-1.5 * LANE, cars=(), dtype=torch.float32, heading=0.0):
    """One ego on a straight 6-lane road along +x: (ego (1, 5), refs (1, T, 5), frames, l, w).

    The frames are drawn directly: lane markings (y = 0, -3.7, ..., -22.2) as pixel columns,
    off-road beyond the outer markings, and each car (x_rear(t), y) as a filled rectangle.
    """
    ego = torch.tensor([[100.0, lane_y, math.cos(heading), math.sin(heading), v]], dtype=torch.float64)
    refs = kinematics.rollout(ego, torch.zeros(1, T, 2, dtype=torch.float64))
    frames = torch.zeros(1, T, 3, DEFAULT_SPEC.rows, DEFAULT_SPEC.cols, dtype=torch.float64)
    for t in range(T):
        centre = refs[0, t, :2] + L / 2 * refs[0, t, 2:4]
        wx = (centre[0] + FWD)[:, None]
        wy = (centre[1] + LEFT)[None, :]
        for k in range(7):
            col = (wy - (-LANE * k)).abs().argmin()
            if (wy - (-LANE * k)).abs().min() < DEFAULT_SPEC.pixel:
                frames[0, t, CH_LANES, :, col] = 1.0
        frames[0, t, CH_OFFROAD] = (
            ((wy > 0) | (wy < -6 * LANE)).to(torch.float64).expand(DEFAULT_SPEC.rows, -1)
        )
        for x_rear, y in cars:
            xr = x_rear(t) if callable(x_rear) else x_rear
            box = ((wx - (xr + L / 2)).abs() <= L / 2) & ((wy - y).abs() <= W / 2)
            frames[0, t, CH_VEHICLES] = torch.maximum(frames[0, t, CH_VEHICLES], box.to(torch.float64))
    lengths = torch.tensor([L], dtype=dtype)
    widths = torch.tensor([W], dtype=dtype)
    return ego.to(dtype), refs.to(dtype), frames.to(dtype), lengths, widths


def _cat(*scenes):
    return tuple(torch.cat(parts) for parts in zip(*scenes, strict=True))


# ---------------------------------------------------------------------------------------------
# The sparse objective against the autograd reference


@pytest.mark.parametrize(
    "cost",
    [
        KmCostConfig(),
        KmCostConfig(alpha=3.0, gamma=0.9, image_power=1.0),
        KmCostConfig(alpha=1.0, normalise=False, mask_scale=1.0),
    ],
    ids=["default", "alpha3", "alpha1-dot"],
)
def test_sparse_objective_matches_km_cost_and_autograd(cost):
    torch.manual_seed(0)
    ego, refs, frames, lengths, widths = _bench_scene(3, horizon=T, dtype=torch.float64)
    # Soften the rasters so that values other than 0 and 1 matter, and add an ego channel.
    frames = torch.cat([frames * 0.8, torch.ones_like(frames[:, :, :1])], dim=2)
    ego = ego.clone()
    ego[1, 4] = 6.0  # below the 10 m/s floor of d_x
    mpc = DfmKmMpc(DfmKmMpcConfig(cost=cost))
    mean, std = mpc._stats(torch.float64, None)
    obj = SparseKmObjective(ego, refs, frames, lengths, widths, cost, mean, std, kinematics.DT)
    for scale in (0.0, 0.7, 2.0):
        z = torch.randn(3, T, 2, dtype=torch.float64) * scale
        ref_terms, ref_grad = mpc.objective_autograd(z, ego, refs, frames, lengths, widths)
        terms = obj.terms(z.transpose(1, 2))
        grad = obj.grad(z.transpose(1, 2)).transpose(1, 2)
        for key in (*KM_TERMS, "total"):
            assert torch.allclose(terms[key], ref_terms[key], rtol=1e-7, atol=1e-12), key
        assert torch.allclose(grad, ref_grad, rtol=1e-7, atol=1e-9 * ref_grad.abs().max())


def test_sparse_planner_equals_autograd_planner():
    ego, refs, frames, lengths, widths = _bench_scene(2, horizon=T, dtype=torch.float64)
    cfg = dict(iterations=6)
    fast = DfmKmMpc(DfmKmMpcConfig(**cfg)).plan(ego, refs, frames, lengths, widths)
    slow = DfmKmMpc(DfmKmMpcConfig(backend="autograd", **cfg)).plan(ego, refs, frames, lengths, widths)
    assert torch.allclose(fast.actions, slow.actions, atol=1e-7)
    assert torch.allclose(fast.cost, slow.cost, rtol=1e-7)
    assert torch.allclose(fast.states, slow.states, atol=1e-6)


def test_frames_without_any_vehicle_or_marking():
    ego, refs, frames, lengths, widths = _road(20.0)
    frames = torch.zeros_like(frames)
    res = DfmKmMpc().plan(ego, refs, frames, lengths, widths)
    assert res.terms["proximity"].item() == res.terms["lane"].item() == 0.0
    assert torch.isfinite(res.actions).all()


# ---------------------------------------------------------------------------------------------
# Behaviour


def test_stopped_car_ahead_makes_the_plan_brake_and_keep_a_gap():
    v = 10.0
    ego, refs, frames, lengths, widths = _road(v, cars=[(100.0 + L + 28.0, -1.5 * LANE)])
    res = DfmKmMpc().plan(ego, refs, frames, lengths, widths)
    assert res.first[0, 0].item() < -1.0  # decelerates now
    nose = res.states[0, :, 0] + L
    assert (100.0 + L + 28.0 - nose).min().item() > 1.0  # the planned trajectory keeps a gap
    assert abs(res.first[0, 1].item()) < 0.01  # in its lane
    # Going on at constant speed would have hit it within the horizon.
    assert (100.0 + L + 28.0 - (refs[0, :, 0] + L)).min().item() < 0


def test_empty_road_at_25_ms_keeps_speed_and_lane():
    ego, refs, frames, lengths, widths = _road(25.0)
    res = DfmKmMpc().plan(ego, refs, frames, lengths, widths)
    assert res.actions[0, :, 0].min().item() > -0.3  # no braking to speak of
    assert res.actions[0, :, 1].abs().max().item() < 0.01  # no turning [rad/s]
    assert (res.states[0, -1, 0] - ego[0, 0]).item() > 0.95 * 25.0 * T * kinematics.DT
    assert abs((res.states[0, -1, 1] - ego[0, 1]).item()) < 0.1
    assert res.terms["proximity"].item() == 0.0


def test_plan_output_is_clamped_to_three_std():
    cfg = DfmKmMpcConfig(action_std=(0.5, 0.02))
    # A car 6 m ahead, 3 m/s slower than the ego: braking hard is the only way to keep a gap.
    ego, refs, frames, lengths, widths = _road(
        10.0, cars=[(lambda t: 100.0 + L + 6.0 + 7.0 * kinematics.DT * (t + 1), -1.5 * LANE)]
    )
    res = DfmKmMpc(cfg).plan(ego, refs, frames, lengths, widths)
    assert res.actions[..., 0].abs().max().item() <= 3 * 0.5 + 1e-6
    assert res.actions[..., 1].abs().max().item() <= 3 * 0.02 + 1e-6
    assert res.first[0, 0].item() == pytest.approx(-1.5)  # hard braking, at the bound
    # A warm start from an out-of-bounds plan comes back clamped too.
    prev = torch.tensor([10.0, -1.0]).expand(1, T, 2)
    warm = DfmKmMpc(DfmKmMpcConfig(action_std=(0.5, 0.02), warm_start=True, iterations=0))
    out = warm.plan(ego, refs, frames, lengths, widths, prev_plan=prev)
    assert torch.allclose(out.actions[0, :-1], torch.tensor([1.5, -0.06]).expand(T - 1, 2))


def test_warm_start_shifts_the_previous_plan():
    ego, refs, frames, lengths, widths = _road(15.0)
    prev = torch.stack([torch.linspace(-1, 1, T), torch.linspace(0.01, 0.03, T)], dim=-1)[None]
    warm = DfmKmMpc(DfmKmMpcConfig(warm_start=True, iterations=0))
    res = warm.plan(ego, refs, frames, lengths, widths, prev_plan=prev)
    assert torch.allclose(res.actions[0, :-1], prev[0, 1:], atol=1e-6)
    assert torch.equal(res.actions[0, -1], torch.zeros(2))
    cold = DfmKmMpc(DfmKmMpcConfig(iterations=0)).plan(ego, refs, frames, lengths, widths, prev_plan=prev)
    assert torch.equal(cold.actions, torch.zeros(1, T, 2))
    # With iterations, the warm start changes where the descent starts from.
    a = DfmKmMpc(DfmKmMpcConfig(warm_start=True)).plan(ego, refs, frames, lengths, widths, prev_plan=prev)
    b = DfmKmMpc(DfmKmMpcConfig()).plan(ego, refs, frames, lengths, widths, prev_plan=prev)
    assert not torch.allclose(a.actions, b.actions)


def test_batched_equals_per_ego_and_is_deterministic():
    scenes = [
        _road(10.0, cars=[(100.0 + L + 28.0, -1.5 * LANE)]),
        _road(25.0, lane_y=-0.5 * LANE),
        _road(18.0, lane_y=-2.5 * LANE, cars=[(lambda t: 90.0 + 1.5 * (t + 1), -2.0 * LANE)]),
    ]
    batch = _cat(*scenes)
    for chunk in (1, 2, 4):
        mpc = DfmKmMpc(DfmKmMpcConfig(chunk_egos=chunk))
        together = mpc.plan(*batch)
        for b, scene in enumerate(scenes):
            alone = mpc.plan(*scene)
            assert torch.allclose(together.actions[b], alone.actions[0], atol=1e-5)
            assert torch.allclose(together.cost[b], alone.cost[0], rtol=1e-5)
    again = DfmKmMpc().plan(*batch)
    once_more = DfmKmMpc().plan(*batch)
    assert torch.equal(again.actions, once_more.actions)
    assert torch.equal(again.cost, once_more.cost)
    for key in KM_TERMS:
        assert torch.equal(again.terms[key], once_more.terms[key])


def test_plan_result_is_consistent():
    ego, refs, frames, lengths, widths = _road(12.0, cars=[(100.0 + L + 15.0, -1.5 * LANE)])
    res = DfmKmMpc().plan(ego, refs, frames, lengths, widths)
    assert res.actions.shape == (1, T, 2) and res.first.shape == (1, 2) and res.states.shape == (1, T, 5)
    assert torch.equal(res.first, res.actions[:, 0])
    assert torch.allclose(res.states, kinematics.rollout(ego, res.actions))
    weights = KmCostConfig().weights
    total = sum(weights[k] * res.terms[k] for k in KM_TERMS)
    assert torch.allclose(res.cost, total)


def test_plan_rejects_bad_input():
    ego, refs, frames, lengths, widths = _road(10.0)
    mpc = DfmKmMpc()
    with pytest.raises(ValueError, match="ref_states"):
        mpc.plan(ego, refs[:, :20], frames, lengths, widths)
    with pytest.raises(ValueError, match="frames"):
        mpc.plan(ego, refs, frames[:, :, :, :100], lengths, widths)
    with pytest.raises(ValueError, match="frames"):
        mpc.plan(ego, refs, frames * 255, lengths, widths)
    with pytest.raises(ValueError, match="widths"):
        mpc.plan(ego, refs, frames, lengths, -widths)
    with pytest.raises(ValueError, match="action_mean/std"):
        DfmKmMpcConfig(action_std=(1.0, 0.0))


def test_bench_mpc_reports_timings():
    out = bench_mpc(batch=2, repeats=1)
    assert out["batch"] == 2 and out["ms_per_step"] > 0
    assert out["ms_per_ego"] == pytest.approx(out["ms_per_step"] / 2)
    assert out["pixels_per_frame"] > 100


def test_bench_mpc_vs_cfm_times_both_planners_and_the_baseline(tmp_path):
    """The A/B benchmark on tiny forward models: every controller timed, ratios against CFM-KM MPC, and
    the baseline's (the step-by-step unroll) actions bit-identical to the inference loop's."""
    from ppuu.models import ForwardModel, model_config, save_forward_model
    from ppuu.train.synthetic import NORMALISER

    for variant in ("cfm-km", "dfm-km"):
        torch.manual_seed(0)
        save_forward_model(tmp_path / variant, ForwardModel(model_config("tiny", variant), NORMALISER))
    out = bench_mpc_vs_cfm(steps=1, rounds=1, cfm_km=str(tmp_path / "cfm-km"),
                           dfm_km=str(tmp_path / "dfm-km"))
    assert out["identical"] is True
    assert set(out["ratios"]) == {"dfm_km_mpc_same_fm", "dfm_km_mpc_same_fm_step_loop", "dfm_km_mpc_learned",
                                  "dfm_km_mpc_learned_step_loop"}
    for k, r in out["ratios"].items():
        f = out["controllers"][k]
        assert r["wall"] == pytest.approx(f["ms"] / out["controllers"]["cfm_km_mpc"]["ms"])
        assert f["predict_ms"] > 0 and f["optimise_ms"] > 0


def test_min_pixel_drops_faint_pixels_and_barely_changes_the_plan():
    # A learned model's frames are dense: a faint haze everywhere, here 0.004 on every channel.
    ego, refs, frames, lengths, widths = _road(15.0, cars=[(100.0 + L + 25.0, -1.5 * LANE)])
    hazy = frames.clamp_min(0.004)
    approx = DfmKmMpc(DfmKmMpcConfig(min_pixel=0.01)).plan(ego, refs, hazy, lengths, widths)
    exact = DfmKmMpc(DfmKmMpcConfig())
    # Exactly the exact planner on the frames with the faint pixels zeroed ...
    cleared = exact.plan(ego, refs, torch.where(hazy > 0.01, hazy, 0.0), lengths, widths)
    assert torch.equal(approx.actions, cleared.actions)
    # ... and close to it on the hazy frames, which differ from the clean ones only by the haze.
    dense = exact.plan(ego, refs, hazy, lengths, widths)
    assert torch.allclose(approx.actions, dense.actions, atol=1e-3)  # measured: 1.5e-5 m/s^2
    assert not torch.equal(approx.actions, dense.actions)
    with pytest.raises(ValueError, match="min_pixel"):
        DfmKmMpcConfig(min_pixel=1.0)
