import math

import pytest
import torch

from ppuu import kinematics
from ppuu.costs import (
    KmCostConfig,
    km_cost,
    km_masks,
    mask_areas,
    mask_values,
    ppuu_cost,
    safety_extents,
)
from ppuu.raster_spec import CH_LANES, CH_OFFROAD, CH_VEHICLES, DEFAULT_SPEC

F64 = torch.float64
PX = DEFAULT_SPEC.pixel
FWD, LEFT = DEFAULT_SPEC.pixel_offsets(dtype=F64)


def _state(x=0.0, y=0.0, theta=0.0, v=10.0):
    return torch.tensor([x, y, math.cos(theta), math.sin(theta), v], dtype=F64)


def _frames(refs, length, cars=(), lines=(), offroad_above=None):
    """Rasters (T, 3, rows, cols) around reference states (T, 5) heading along +x.

    cars: (x_centre(t) callable or float, y_centre, length, width) drawn as filled rectangles;
    lines: world y of lane markings, each one pixel column; offroad_above: world y above which
    everything is off-road.
    """
    T = refs.shape[0]
    out = torch.zeros(T, 3, DEFAULT_SPEC.rows, DEFAULT_SPEC.cols, dtype=F64)
    for t in range(T):
        cx = refs[t, 0] + length / 2
        cy = refs[t, 1]
        wx = (cx + FWD)[:, None]
        wy = (cy + LEFT)[None, :]
        for y in lines:
            col = (wy - y).abs().argmin()
            out[t, CH_LANES, :, col] = 1.0
        if offroad_above is not None:
            out[t, CH_OFFROAD] = (wy > offroad_above).to(F64).expand(DEFAULT_SPEC.rows, -1)
        for x_c, y_c, cl, cw in cars:
            xc = x_c(t) if callable(x_c) else x_c
            box = ((wx - xc).abs() <= cl / 2) & ((wy - y_c).abs() <= cw / 2)
            out[t, CH_VEHICLES] = torch.maximum(out[t, CH_VEHICLES], box.to(F64))
    return out


# ---------------------------------------------------------------------------------------------
# C^km


def test_km_cost_gradcheck_wrt_states():
    torch.manual_seed(0)
    B, T = 2, 3
    ref = torch.stack([_state(0, 0, 0.0, 7.0), _state(3, -2, 0.1, 8.0)])
    refs = kinematics.rollout(ref, torch.zeros(B, T, 2, dtype=F64))
    # KM states near the reference: shifted and rotated, speeds below 10 m/s (d_x is then constant).
    dtheta = torch.randn(B, T, dtype=F64) * 0.05
    th = torch.atan2(refs[..., 3], refs[..., 2]) + dtheta
    states = torch.cat(
        [
            refs[..., :2] + torch.randn(B, T, 2, dtype=F64) * 0.8,
            torch.stack([th.cos(), th.sin()], -1),
            refs[..., 4:] - 1.0,
        ],
        dim=-1,
    ).requires_grad_(True)
    frames = (torch.rand(B, T, 3, DEFAULT_SPEC.rows, DEFAULT_SPEC.cols, dtype=F64) > 0.7).to(F64)
    frames = frames * torch.rand_like(frames)
    lengths = torch.tensor([4.5, 5.0], dtype=F64)
    widths = torch.tensor([1.8, 2.0], dtype=F64)
    actions = torch.randn(B, T, 2, dtype=F64)

    for cfg in (KmCostConfig(), KmCostConfig(alpha=3.0, normalise=False, mask_scale=1.0)):

        def fn(s, cfg=cfg):
            c = km_cost(s, refs, frames, lengths, widths, actions, cfg)
            return torch.stack([c["proximity"], c["lane"], c["offroad"], c["destination"], c["total"]])

        assert torch.autograd.gradcheck(fn, (states,), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_masks_are_one_at_the_car_edges_and_zero_beyond_the_safety_extents():
    L, W, v = 4.5, 1.8, 20.0
    cfg = KmCostConfig()
    dx, dy = safety_extents(torch.tensor(v, dtype=F64), torch.tensor(L), torch.tensor(W), cfg)
    assert dx.item() == pytest.approx(1.5 * (max(10.0, v) + L) + 1.0)  # the paper's d_x
    assert dy.item() == pytest.approx(W / 2 + 3.7)

    def masks(b1, b2):
        b1 = torch.as_tensor(b1, dtype=F64)
        b2 = torch.as_tensor(b2, dtype=F64)
        return mask_values(b1, b2, dx, dy, torch.tensor(L), torch.tensor(W), cfg.alpha)

    # Front and rear edges: M^car is 1 across the whole edge (flat nose); both masks are 1 at corners.
    across = torch.linspace(-W / 2, W / 2, 7, dtype=F64)
    for sign in (1.0, -1.0):
        car, side = masks(sign * L / 2 * torch.ones(7, dtype=F64), across)
        assert torch.allclose(car, torch.ones(7, dtype=F64))
        assert torch.allclose(side[[0, -1]], torch.ones(2, dtype=F64))
        assert bool((side[1:-1] > 1).all())  # M^side keeps rising towards the centre line
    # Beyond d_x ahead/behind or d_y sideways both vanish; just inside they do not.
    for b1, b2 in ((dx + 0.01, 0.0), (-dx - 0.01, 0.0), (0.0, dy + 0.01), (0.0, -dy - 0.01), (dx, dy)):
        car, side = masks(b1, b2)
        assert car.item() == 0.0 and side.item() == 0.0
    car, side = masks(dx - 0.5, dy - 0.5)
    assert car.item() > 0 and side.item() > 0

    # On the pixel grid, with the KM state on the reference, the masks vanish outside the extents.
    s = _state(10.0, 3.0, 0.0, v)[None]
    car, side = km_masks(s, s, torch.tensor([L], dtype=F64), torch.tensor([W], dtype=F64), cfg)
    outside = (FWD.abs()[:, None] >= dx) | (LEFT.abs()[None, :] >= dy)
    assert bool((car[0][outside] == 0).all()) and bool((side[0][outside] == 0).all())
    assert bool((car[0][~outside] > 0).all())


def test_mask_areas_match_the_pixel_sums_when_the_mask_fits_the_raster():
    L, W, v = 4.5, 1.8, 5.0  # d_x = 22.75 m < 36 m: the mask lies inside the raster
    cfg = KmCostConfig()
    s = _state(0.0, 0.0, 0.0, v)[None]
    car, side = km_masks(s, s, torch.tensor([L], dtype=F64), torch.tensor([W], dtype=F64), cfg)
    z_car, z_side = mask_areas(torch.tensor(v, dtype=F64), torch.tensor(L), torch.tensor(W), cfg)
    assert car.sum().item() == pytest.approx(z_car.item(), rel=0.01)
    assert side.sum().item() == pytest.approx(z_side.item(), rel=0.01)


def test_masks_follow_the_km_state_shift_and_rotation():
    L, W = 4.5, 1.8
    cfg = KmCostConfig()
    ref = _state(50.0, -5.0, 0.0, 10.0)[None]
    # The KM state 3.7 m to the left of the reference: the mask peak moves 6 columns left.
    moved = _state(50.0, -5.0 + 3.7, 0.0, 10.0)[None]
    l_t, w_t = torch.tensor([L], dtype=F64), torch.tensor([W], dtype=F64)
    _, side_ref = km_masks(ref, ref, l_t, w_t, cfg)
    _, side_moved = km_masks(moved, ref, l_t, w_t, cfg)
    peak_ref = LEFT[side_ref[0].sum(0).argmax()]
    peak_moved = LEFT[side_moved[0].sum(0).argmax()]
    assert peak_moved - peak_ref == pytest.approx(3.7, abs=PX)
    # Rotated left by 0.1 rad about the centre: far-ahead rows see the mask shifted left by ~f * 0.1.
    th = 0.1
    centre = ref[0, :2] + L / 2 * ref[0, 2:4]
    u = torch.tensor([math.cos(th), math.sin(th)], dtype=F64)
    rotated = torch.cat([centre - L / 2 * u, u, ref[0, 4:]])[None]
    _, side_rot = km_masks(rotated, ref, l_t, w_t, cfg)
    row = int((FWD - 20.0).abs().argmin())  # 20 m ahead
    assert LEFT[side_rot[0, row].argmax()].item() == pytest.approx(20.0 * math.tan(th), abs=PX)


def _car_ahead_scene(gap, T=10, v=10.0, L=4.5, W=1.8):
    """Ego and a car gap metres ahead (bumper to bumper) moving at the ego's speed."""
    ego = _state(0.0, -5.55, 0.0, v)[None]
    refs = kinematics.rollout(ego, torch.zeros(1, T, 2, dtype=F64))[0]

    def car_x(t):
        return L + gap + L / 2 + v * kinematics.DT * (t + 1)

    cars = [(car_x, -5.55, L, W)] if gap is not None else []
    frames = _frames(refs, L, cars=cars, lines=(-3.7, -7.4))[None]
    return ego, refs[None], frames, torch.tensor([L], dtype=F64), torch.tensor([W], dtype=F64), car_x


def test_vehicle_ahead_raises_proximity_and_a_gradient_step_moves_the_plan_away():
    T = 10
    ego, refs, frames, lengths, widths, car_x = _car_ahead_scene(gap=6.0, T=T)
    _, _, empty, *_ = _car_ahead_scene(gap=None, T=T)
    a = torch.zeros(1, T, 2, dtype=F64, requires_grad=True)
    states = kinematics.rollout(ego, a)
    with_car = km_cost(states, refs, frames, lengths, widths, a)
    without = km_cost(states, refs, empty, lengths, widths, a)
    assert with_car["proximity"].item() > 0.05
    assert without["proximity"].item() == 0.0
    assert with_car["lane"].item() == pytest.approx(without["lane"].item())

    (g,) = torch.autograd.grad(with_car["total"].sum(), a)
    assert bool((g[0, :-1, 0] > 0).all())  # braking lowers the cost at every step with a lever arm
    step = (a - 0.5 * g / g.abs().max()).detach()
    new_states = kinematics.rollout(ego, step)
    new = km_cost(new_states, refs, frames, lengths, widths, step)
    assert new["proximity"].item() < with_car["proximity"].item()

    def gaps(s):
        return torch.tensor([car_x(t) - 4.5 / 2 - (s[0, t, 0] + 4.5) for t in range(T)])

    assert bool((gaps(new_states) >= gaps(states.detach()) - 1e-12).all())
    assert gaps(new_states)[-1] > gaps(states.detach())[-1] + 0.05


def test_km_cost_terms_jerk_and_destination():
    T = 5
    ego = _state(0.0, 0.0, 0.0, 10.0)[None]
    actions = torch.zeros(1, T, 2, dtype=F64)
    actions[0, 2, 0] = 1.0  # one step of +1: two jumps of 1
    states = kinematics.rollout(ego, actions)
    frames = torch.zeros(1, T, 3, DEFAULT_SPEC.rows, DEFAULT_SPEC.cols, dtype=F64)
    c = km_cost(states, states, frames, torch.tensor([4.5]), torch.tensor([1.8]), actions)
    assert c["jerk"].item() == pytest.approx(2.0 / T)
    assert c["destination"].item() == pytest.approx(-(states[0, -1, 0] - states[0, 0, 0]).item())
    assert c["proximity"].item() == c["lane"].item() == c["offroad"].item() == 0.0
    assert c["total"].item() == pytest.approx(0.1 * c["jerk"].item() + 0.001 * c["destination"].item())


def test_km_cost_rejects_bad_shapes():
    s = torch.zeros(1, 4, 5, dtype=F64)
    frames = torch.zeros(1, 4, 3, 100, 24, dtype=F64)
    with pytest.raises(ValueError, match="frames"):
        km_cost(s, s, frames, torch.ones(1), torch.ones(1), torch.zeros(1, 4, 2, dtype=F64))
    with pytest.raises(ValueError, match="actions"):
        km_cost(s, s, frames, torch.ones(1), torch.ones(1), torch.zeros(1, 3, 2, dtype=F64))
    with pytest.raises(ValueError, match="alpha"):
        KmCostConfig(alpha=0.5)


# ---------------------------------------------------------------------------------------------
# PPUU cost


def _single(T=1):
    return torch.zeros(T, 3, DEFAULT_SPEC.rows, DEFAULT_SPEC.cols)


def test_ppuu_proximity_is_one_for_a_touching_car_and_zero_without_cars():
    L, W, v = 4.5, 1.8, 25.0
    frames = _single(3)
    rows = (FWD > L / 2) & (FWD < L / 2 + L)  # a car whose rear touches the ego's nose
    cols = LEFT.abs() < W / 2
    frames[0, CH_VEHICLES] = (rows[:, None] & cols[None, :]).float()
    # frame 1: a car overlapping the ego's side by more than PPUU's tolerated 1 m; frame 2: nothing
    frames[1, CH_VEHICLES] = ((FWD.abs() < L / 2)[:, None] & ((LEFT - 1.2).abs() < W / 2)[None, :]).float()
    c = ppuu_cost(frames, torch.tensor(L), torch.tensor(W), torch.tensor(v))
    assert c["proximity"].shape == (3,)
    assert c["proximity"][0].item() == pytest.approx(1.0, abs=0.03)
    assert c["proximity"][1].item() == pytest.approx(1.0)
    assert c["proximity"][2].item() == 0.0
    assert bool((c["lane"] == 0).all()) and bool((c["offroad"] == 0).all())


def test_ppuu_proximity_falls_to_zero_at_the_safe_distance():
    L, W, v = 4.5, 1.8, 10.0
    safe = 1.5 * v + 1.0
    frames = _single(2)
    cols = LEFT.abs() < W / 2
    near = (FWD - (L / 2 + safe / 2)).abs() < PX / 2  # one row half-way to the safe distance
    far = (FWD - (L / 2 + safe + 1.0)).abs() < PX / 2  # one row beyond it
    frames[0, CH_VEHICLES] = (near[:, None] & cols[None, :]).float()
    frames[1, CH_VEHICLES] = (far[:, None] & cols[None, :]).float()
    c = ppuu_cost(frames, L, W, torch.full((2,), v))
    assert 0.3 < c["proximity"][0].item() < 0.7
    assert c["proximity"][1].item() == 0.0


def test_ppuu_lane_cost_peaks_when_the_ego_straddles_a_line():
    L, W, v = 4.5, 1.8, 10.0
    frames = _single(DEFAULT_SPEC.cols)
    for j in range(DEFAULT_SPEC.cols):
        frames[j, CH_LANES, :, j] = 1.0  # a lane line in column j
    lane = ppuu_cost(frames, L, W, v)["lane"]
    centre = {11, 12}  # the two columns either side of the centre line
    assert set(torch.nonzero(lane == lane.max()).flatten().tolist()) == centre
    assert lane.max().item() == pytest.approx(1 - (PX / 2) / (3.7 / 2))
    far = LEFT.abs() >= 3.7 / 2  # half a lane away: no cost
    assert bool((lane[far] == 0).all())
    assert bool((lane[:12].diff() >= 0).all()) and bool((lane[12:].diff() <= 0).all())
    # Off-road uses the same mask.
    frames[:, CH_OFFROAD] = frames[:, CH_LANES]
    assert torch.equal(ppuu_cost(frames, L, W, v)["offroad"], lane)


def test_ppuu_cost_broadcasts_over_batch_and_time():
    frames = torch.zeros(2, 5, 4, DEFAULT_SPEC.rows, DEFAULT_SPEC.cols)
    frames[1, 3, CH_OFFROAD] = 1.0
    c = ppuu_cost(frames, torch.tensor([4.5, 5.0])[:, None], 1.8, torch.full((2, 5), 12.0))
    assert c["offroad"].shape == (2, 5)
    # The lateral ramp is 1 on the centre line, which falls between two pixel columns.
    peak = 1 - (PX / 2) / (3.7 / 2)
    assert c["offroad"][1, 3].item() == pytest.approx(peak)
    assert c["offroad"].sum().item() == pytest.approx(peak)
