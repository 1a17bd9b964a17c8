"""The ego-centred rasteriser: pixel placement, rotation, anti-aliasing, culling, full and single-ego
rasters (the static map's own tests: test_static_map.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ppuu.bench.raster import jam_scene

# The map tests' road builder (tests/ppuu is on sys.path under pytest's default import mode).
from ppuu.raster import (
    Rasteriser,
    gather_neighbours,
    render_ego,
    render_static,
    render_vehicles,
    select_neighbours,
    to_uint8,
)
from ppuu.raster_spec import CH_EGO, CH_LANES, CH_OFFROAD, CH_VEHICLES, DEFAULT_SPEC
from ppuu.static_map import StaticMap, straight_road

P = DEFAULT_SPEC.pixel
ROWS, COLS = DEFAULT_SPEC.rows, DEFAULT_SPEC.cols
LANE = 3.7


def box(x, y, angle=0.0, length=4.6, width=1.8):
    return [x, y, math.cos(angle), math.sin(angle), length, width]


def render_one(ego_xy, ego_angle, boxes):
    """Vehicle channel (rows, cols) of one ego seeing `boxes` (list of box rows)."""
    c = torch.tensor([ego_xy], dtype=torch.float32)
    h = torch.tensor([[math.cos(ego_angle), math.sin(ego_angle)]], dtype=torch.float32)
    b = torch.tensor([boxes], dtype=torch.float32)
    return render_vehicles(c, h, b)[0]


def interval_overlap(lo, hi, a, b):
    """Length of [lo, hi] & [a, b], element-wise (NumPy)."""
    return np.clip(np.minimum(hi, b) - np.maximum(lo, a), 0.0, None)


def exact_aligned_coverage(forward, left, length, width):
    """Exact pixel coverage of an ego-aligned box centred at (forward, left) [m] in the ego frame."""
    f, l = (t.double().numpy() for t in DEFAULT_SPEC.pixel_offsets())
    rows = interval_overlap(f - P / 2, f + P / 2, forward - length / 2, forward + length / 2) / P
    cols = interval_overlap(l - P / 2, l + P / 2, left - width / 2, left + width / 2) / P
    return np.outer(rows, cols)


# ------------------------------------------------------------------------------- vehicles


def test_car_ahead_in_same_lane_covers_expected_pixels():
    # A 4.6 x 1.8 m car 10 m ahead: it spans forward offsets [7.7, 12.3] m, i.e. pixel rows
    # 58 - 12.3/0.617 ... 58 - 7.7/0.617: row 38 (43 % covered) to row 46 (2 %), 39..45 full;
    # laterally [-0.9, 0.9] m: columns 11 and 12 full, 10 and 13 at 0.283/0.617 = 46 %.
    img = render_one((100.0, -1.85), 0.0, [box(110.0, -1.85)]).double().numpy()
    rows = np.nonzero(img.sum(1))[0]
    cols = np.nonzero(img.sum(0))[0]
    assert rows.tolist() == list(range(38, 47))
    assert cols.tolist() == [10, 11, 12, 13]
    assert np.allclose(img[39:46, 11:13], 1.0)
    # Row i spans forward offsets [(57.5 - i) P, (58.5 - i) P].
    assert img[38, 11] == pytest.approx((12.3 - 19.5 * P) / P, abs=1e-4)
    assert img[46, 11] == pytest.approx((12.5 * P - 7.7) / P, abs=1e-4)
    assert img[42, 10] == pytest.approx((0.9 - P) / P, abs=1e-4)
    assert np.allclose(img, exact_aligned_coverage(10.0, 0.0, 4.6, 1.8), atol=1e-5)


def test_sub_pixel_offsets_match_exact_coverage_for_aligned_boxes():
    rng = np.random.default_rng(0)
    for _ in range(20):
        fwd, left = rng.uniform(-30, 30), rng.uniform(-5, 5)
        length, width = rng.uniform(3.5, 15), rng.uniform(1.5, 2.6)
        # Ego at an arbitrary pose; the box is placed at (fwd, left) in its frame, same heading.
        theta = rng.uniform(-math.pi, math.pi)
        u = np.array([math.cos(theta), math.sin(theta)])
        n = np.array([-u[1], u[0]])
        ego = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50)])
        c = ego + fwd * u + left * n
        img = render_one(tuple(ego), theta, [box(c[0], c[1], theta, length, width)])
        expected = exact_aligned_coverage(fwd, left, length, width)
        assert np.allclose(img.double().numpy(), expected, atol=2e-4)


def test_box_rotated_90_degrees_covers_the_transposed_footprint():
    # Heading to the ego's left: the 4.6 m length runs across the raster, the 1.8 m width along it.
    turned = render_one((0.0, 0.0), 0.0, [box(8.0, 1.0, math.pi / 2)])
    swapped = render_one((0.0, 0.0), 0.0, [box(8.0, 1.0, 0.0, length=1.8, width=4.6)])
    assert torch.allclose(turned, swapped, atol=1e-5)
    assert torch.allclose(turned.double(), torch.from_numpy(exact_aligned_coverage(8, 1, 1.8, 4.6)),
                          atol=1e-5)


def test_vehicle_channel_is_invariant_to_rotating_the_world():
    rng = np.random.default_rng(1)
    local = [(12.0, 2.0, 0.1), (-7.0, -3.5, -0.3), (25.0, 0.4, 1.2), (-20.0, 5.0, 2.5)]
    ref = render_one((0.0, 0.0), 0.0, [box(f, l, a) for f, l, a in local])
    for _ in range(5):
        theta = rng.uniform(-math.pi, math.pi)
        ego = rng.uniform(-300, 300, size=2)
        u = np.array([math.cos(theta), math.sin(theta)])
        n = np.array([-u[1], u[0]])
        world = [box(*(ego + f * u + l * n), theta + a) for f, l, a in local]
        img = render_one(tuple(ego), theta, world)
        assert torch.allclose(img, ref, atol=2e-4)


def test_car_to_the_left_appears_in_low_columns():
    left = render_one((50.0, -5.55), 0.0, [box(53.0, -5.55 + LANE)])
    right = render_one((50.0, -5.55), 0.0, [box(53.0, -5.55 - LANE)])
    left_cols = torch.nonzero(left.sum(0)).flatten()
    right_cols = torch.nonzero(right.sum(0)).flatten()
    # 3.7 m = 6 pixels left of the centre line (between columns 11 and 12): columns 4..7.
    assert left_cols.tolist() == [4, 5, 6, 7]
    assert right_cols.tolist() == [16, 17, 18, 19]
    # And for an ego facing -y (its left is +x), a car at larger x is on its left.
    facing_south = render_one((0.0, 0.0), -math.pi / 2, [box(3.7, -3.0, -math.pi / 2)])
    assert torch.nonzero(facing_south.sum(0)).flatten().max() < COLS // 2


def test_antialiased_coverage_sums_to_area_for_any_offset_and_angle():
    rng = np.random.default_rng(2)

    def area_seen(length, width, angle):
        # Anywhere, as long as the whole box is inside the raster.
        c, s = abs(math.cos(angle)), abs(math.sin(angle))
        reach_f = 0.5 * (length * c + width * s) + P
        reach_l = 0.5 * (length * s + width * c) + P
        fwd = rng.uniform(-36.1 + reach_f, 36.1 - reach_f)
        left = rng.uniform(-7.4 + reach_l, 7.4 - reach_l)
        img = render_one((0.0, 0.0), 0.0, [box(fwd, left, angle, length, width)])
        assert float(img.max()) <= 1.0
        return float(img.double().sum()) * P * P

    for _ in range(60):
        length, width = rng.uniform(3.0, 5.5), rng.uniform(1.4, 2.2)  # cars, any angle
        angle = rng.uniform(-math.pi, math.pi)
        assert area_seen(length, width, angle) == pytest.approx(length * width, rel=0.01)
    for _ in range(20):
        length, width = rng.uniform(8.0, 25.0), rng.uniform(2.2, 2.6)  # trucks, on the road
        angle = rng.uniform(-0.3, 0.3)
        assert area_seen(length, width, angle) == pytest.approx(length * width, rel=0.01)
    for _ in range(20):
        length, width = 2.0, 0.7  # a motorcycle: thinner than the anti-aliasing ramp at 45 deg
        angle = rng.uniform(-math.pi, math.pi)
        assert area_seen(length, width, angle) == pytest.approx(length * width, rel=0.03)


def test_touching_cars_leave_no_seam_and_overlaps_clamp():
    # Bumper to bumper at a sub-pixel offset: the two read exactly as one 9.2 m box.
    joint = 10.0 + 0.37 * P
    img = render_one((0.0, 0.0), 0.0, [box(joint - 2.3, 0.0), box(joint + 2.3, 0.0)])
    assert np.allclose(img.double().numpy(), exact_aligned_coverage(joint, 0.0, 9.2, 1.8), atol=1e-5)
    overlap = render_one((0.0, 0.0), 0.0, [box(5.0, 0.0), box(5.5, 0.1)])
    assert float(overlap.max()) == 1.0


def test_rendering_carries_no_gradient():
    c = torch.zeros(1, 2, requires_grad=True)
    h = torch.tensor([[1.0, 0.0]], requires_grad=True)
    out = render_vehicles(c, h, torch.tensor([[box(5, 0)]], requires_grad=True))
    assert not out.requires_grad and float(out.sum()) > 0


def test_padding_rows_are_ignored():
    c = torch.zeros(2, 2)
    h = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    boxes = torch.tensor([[box(5, 0), box(-5, 0)], [box(9, 1), [0.0] * 6]])
    mask = torch.tensor([[True, True], [True, False]])
    out = render_vehicles(c, h, boxes, mask)
    assert torch.allclose(out[1], render_one((0, 0), 0.0, [box(9, 1)]))
    assert torch.allclose(out[0], render_one((0, 0), 0.0, [box(5, 0), box(-5, 0)]))


def test_render_ego_is_a_centred_aligned_box():
    lengths = torch.tensor([4.6, 12.0, 3.9])
    widths = torch.tensor([1.8, 2.5, 1.6])
    ego = render_ego(lengths, widths)
    assert ego.shape == (3, ROWS, COLS)
    for k in range(3):
        area = float(ego[k].double().sum()) * P * P
        assert area == pytest.approx(float(lengths[k] * widths[k]), rel=1e-4)
        assert torch.equal(ego[k], ego[k].flip(1))  # symmetric left-right about the centre line
        assert torch.equal(ego[k], ego[k].flip(0))  # and about row 58
        expected = exact_aligned_coverage(0.0, 0.0, float(lengths[k]), float(widths[k]))
        assert np.allclose(ego[k].double().numpy(), expected, atol=1e-5)
    same = render_vehicles(torch.zeros(1, 2), torch.tensor([[1.0, 0.0]]),
                           torch.tensor([[box(0.0, 0.0, 0.0, 4.6, 1.8)]]))
    assert torch.allclose(ego[0], same[0], atol=1e-6)


# ------------------------------------------------------------------------------- neighbours


def _world():
    vehicles = torch.tensor(
        [
            box(100.0, -1.85),  # 0: the ego
            box(108.0, -1.85),  # 1: ahead in its lane
            box(95.0, -5.55, 0.05),  # 2: behind-right
            box(145.0, -1.85, 0.0, 20.0, 2.6),  # 3: truck, centre beyond the raster, rear inside
            box(160.0, -1.85),  # 4: far ahead, invisible
            box(100.0, -20.0),  # 5: far to the side, invisible
        ],
        dtype=torch.float32,
    )
    return vehicles


def test_ego_never_sees_itself():
    vehicles = _world()
    c, h = vehicles[:1, :2], vehicles[:1, 2:4]
    ego_idx, veh_idx = select_neighbours(c, h, vehicles, exclude=[[0]])
    assert 0 not in veh_idx.tolist()
    assert sorted(veh_idx.tolist()) == [1, 2, 3]
    boxes, mask = gather_neighbours(c, h, vehicles, exclude=torch.tensor([0]))
    assert mask.sum() == 3 and not (boxes[mask][:, 0] == 100.0).any()
    static = straight_road(lanes=3)
    rast = Rasteriser(static)
    seen = rast.render(c, h, vehicles[:1, 4], vehicles[:1, 5], vehicles, exclude=[0])
    assert seen[0, CH_VEHICLES, 55:62, 10:14].max() == 0  # nothing where the ego itself is
    assert seen[0, CH_EGO, 55:62, 11:13].min() == 255  # its footprint lives in channel 3 only
    blind = rast.render(c, h, vehicles[:1, 4], vehicles[:1, 5], vehicles)
    assert blind[0, CH_VEHICLES, 55:62, 11:13].min() == 255  # without the exclusion it would


def test_culling_keeps_everything_that_touches_the_raster():
    vehicles = _world()
    ego = vehicles[0]
    c, h = ego[None, :2], ego[None, 2:4]
    culled = render_vehicles(c, h, *gather_neighbours(c, h, vehicles, exclude=[[0]]))
    everything = render_vehicles(c, h, vehicles[None, 1:])
    assert torch.equal(culled, everything)
    assert culled[0, 0].max() == 1.0  # the truck's rear reaches row 0


def test_culling_is_conservative_in_a_jam():
    static, vehicles = jam_scene(seed=3)
    pick = torch.arange(5, len(vehicles), 37)
    c, h = vehicles[pick, :2], vehicles[pick, 2:4]
    culled = render_vehicles(c, h, *gather_neighbours(c, h, vehicles, exclude=pick))
    mask = torch.ones(len(pick), len(vehicles), dtype=torch.bool)
    mask[torch.arange(len(pick)), pick] = False
    full = render_vehicles(c, h, vehicles.expand(len(pick), -1, -1), mask)
    assert torch.allclose(culled, full, atol=1e-6)


def test_exclusion_formats_agree():
    vehicles = _world()
    c = vehicles[:2, :2]
    h = vehicles[:2, 2:4]
    a = select_neighbours(c, h, vehicles, exclude=[[0], [1]])
    b = select_neighbours(c, h, vehicles, exclude=torch.tensor([0, 1]))
    d = select_neighbours(c, h, vehicles, exclude=torch.tensor([[0, -1], [1, -1]]))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    for x, y in zip(a, d, strict=True):
        assert torch.equal(x, y)
    with pytest.raises(ValueError, match="only 6 vehicles"):
        select_neighbours(c, h, vehicles, exclude=[[0], [9]])


# ------------------------------------------------------------------------------- full rasters


def test_batch_equals_single_renders_and_uint8_matches_float():
    static, vehicles = jam_scene(seed=4)
    rast = Rasteriser(static, chunk=7)
    pick = torch.arange(40, 360, 16)
    args = (vehicles[pick, :2], vehicles[pick, 2:4], vehicles[pick, 4], vehicles[pick, 5])
    batch = rast.render(*args, vehicles, exclude=pick)
    assert batch.dtype == torch.uint8 and batch.shape == (len(pick), 4, ROWS, COLS)
    for k in range(len(pick)):
        one = rast.render(*(a[k : k + 1] for a in args), vehicles, exclude=pick[k : k + 1])
        assert torch.equal(one[0], batch[k])
    as_float = rast.render(*args, vehicles, exclude=pick, dtype=torch.float32)
    assert float(as_float.min()) >= 0.0 and float(as_float.max()) <= 1.0
    diff = (to_uint8(as_float).int() - batch.int()).abs()
    assert int(diff.max()) <= 1
    # Every channel is populated in a jam.
    for ch in (CH_LANES, CH_VEHICLES, CH_OFFROAD, CH_EGO):
        assert int(batch[:, ch].max()) == 255


def test_huge_batches_stay_exact():
    # Many egos in one call (planner predictions): expanded indices grow large, results must not.
    static, vehicles = jam_scene(seed=5)
    pick = torch.full((3000,), 100, dtype=torch.long)
    rast = Rasteriser(static, chunk=4096)
    many = rast.render(vehicles[pick, :2], vehicles[pick, 2:4], vehicles[pick, 4],
                       vehicles[pick, 5], vehicles, exclude=pick)
    one = rast.render(vehicles[pick[:1], :2], vehicles[pick[:1], 2:4], vehicles[pick[:1], 4],
                      vehicles[pick[:1], 5], vehicles, exclude=pick[:1])
    assert torch.equal(many, one.expand_as(many))


def test_footprint_follows_the_egos_sizes():
    static, vehicles = jam_scene(seed=7)
    rast = Rasteriser(static)
    pick = torch.tensor([50, 120])
    c, h = vehicles[pick, :2], vehicles[pick, 2:4]
    for lengths, widths in [([4.6, 12.0], [1.8, 2.5]), ([3.9, 5.1], [1.6, 2.0]), ([3.9, 5.1], [1.6, 2.0])]:
        lengths, widths = torch.tensor(lengths), torch.tensor(widths)
        out = rast.render(c, h, lengths, widths, vehicles, exclude=pick, dtype=torch.float32)
        assert torch.allclose(out[:, CH_EGO], render_ego(lengths, widths), atol=1e-6)


def test_empty_inputs():
    static, vehicles = jam_scene(seed=8)
    rast = Rasteriser(static)
    none = rast.render(torch.zeros(0, 2), torch.zeros(0, 2), torch.zeros(0), torch.zeros(0), vehicles)
    assert none.shape == (0, 4, ROWS, COLS)
    alone = rast.render(torch.tensor([[100.0, -1.85]]), torch.tensor([[1.0, 0.0]]), torch.tensor([4.6]),
                        torch.tensor([1.8]), torch.zeros(0, 6))
    assert int(alone[0, CH_VEHICLES].max()) == 0 and int(alone[0, CH_LANES].max()) >= 127


def test_render_is_deterministic():
    static, vehicles = jam_scene(seed=6)
    rast = Rasteriser(static)
    pick = torch.arange(30, 200, 9)
    args = (vehicles[pick, :2], vehicles[pick, 2:4], vehicles[pick, 4], vehicles[pick, 5], vehicles)
    assert torch.equal(rast.render(*args, exclude=pick), rast.render(*args, exclude=pick))


# ------------------------------------------------------------------------------- single-ego fast path
#
# `Rasteriser.render_single` (NumPy) must give `render`'s uint8 raster.  It is not bit-exact: torch
# computes in float32 (its sampling grid too), the fast path its coordinates in float64, so a value
# whose 255 v + 1/2 lies within float32 rounding of an integer may truncate to the neighbouring count.
# That happens on well under 1% of the pixels (almost all in the lane channel, whose sampling
# coordinates are largest); the ego footprint channel is exact.  Against grid_sample in float64 the
# fast path's static channels are exact (tested on the I-80 map with a tolerance of 1e-4).


def single_vs_render(rast, centre, angle, length, width, vehicles, exclude=None):
    """|fast - render| (4, rows, cols) int for one ego; float32 inputs to both paths."""
    c = np.asarray(centre, dtype=np.float32)
    h = np.array([math.cos(angle), math.sin(angle)], dtype=np.float32)
    length, width = float(np.float32(length)), float(np.float32(width))
    veh = np.asarray(vehicles, dtype=np.float32).reshape(-1, 6)
    ref = rast.render(torch.from_numpy(c[None]), torch.from_numpy(h[None]), torch.tensor([length]),
                      torch.tensor([width]), torch.from_numpy(veh),
                      exclude=None if exclude is None else [[exclude]])[0].numpy()
    fast = rast.render_single(c, h, length, width, veh, exclude)
    assert fast.dtype == np.uint8 and fast.shape == (4, ROWS, COLS)
    return np.abs(fast.astype(np.int64) - ref.astype(np.int64))


def random_angle(rng, k):
    """Cycle through aligned, sub-degree, ~2 degree and arbitrary headings."""
    return [0.0, rng.normal(0.0, 0.005), rng.choice([-1, 1]) * rng.uniform(0.03, 0.04),
            rng.uniform(-math.pi, math.pi)][k % 4]


def assert_close(diffs, pixels):
    diffs = np.stack(diffs)
    assert int(diffs.max()) <= 1
    assert diffs[:, CH_EGO].max() == 0
    assert (diffs > 0).sum() <= 0.005 * pixels


def test_render_single_matches_render_in_a_jam():
    static, vehicles = jam_scene(seed=9)
    rast = Rasteriser(static)
    veh = vehicles.numpy()
    rng = np.random.default_rng(10)
    diffs = []
    for k in range(80):
        e = int(rng.integers(0, len(veh)))
        base = math.atan2(veh[e, 3], veh[e, 2])
        centre = veh[e, :2] + rng.normal(0.0, 0.3, 2)
        size = (4.6, 1.8) if k % 3 else (veh[e, 4], veh[e, 5])
        diffs.append(single_vs_render(rast, centre, base + random_angle(rng, k), *size, veh, exclude=e))
    assert_close(diffs, 80 * 4 * ROWS * COLS)
    # The scene is a jam: every channel but the ego's differs from the empty raster somewhere.
    one = rast.render_single(veh[100, :2], veh[100, 2:4], 4.6, 1.8, veh, 100)
    assert int(one[CH_VEHICLES].max()) == 255 and int(one[CH_LANES].max()) >= 200


@pytest.fixture(scope="module")
def i80():
    """The real I-80 road (the bundled net), rasterised as the co-simulation does."""
    from cosim.sim.network import RoadMap
    from cosim.sim.render import static_map_of

    roadmap = RoadMap.default()
    return roadmap, Rasteriser(static_map_of(roadmap))


def random_traffic(rng, centre, count):
    """Cars and trucks (V, 6) scattered around a point, in all orientations near the road's."""
    x = centre[0] + rng.uniform(-45.0, 45.0, count)
    y = centre[1] + rng.uniform(-12.0, 12.0, count)
    angle = np.where(rng.random(count) < 0.8, rng.normal(0.0, 0.05, count),
                     rng.uniform(-math.pi, math.pi, count))
    truck = rng.random(count) < 0.15
    length = np.where(truck, rng.uniform(8.0, 20.0, count), rng.uniform(3.5, 5.5, count))
    width = np.where(truck, 2.5, rng.uniform(1.6, 2.1, count))
    return np.column_stack([x, y, np.cos(angle), np.sin(angle), length, width])


def test_render_single_matches_render_on_the_i80_map(i80):
    roadmap, rast = i80
    x0, y0, x1, y1 = roadmap.bounds
    rng = np.random.default_rng(11)
    diffs = []
    for k in range(60):
        # On the road mostly; some poses at and beyond the map's edges (border padding).
        if k % 6 == 5:
            centre = np.array([rng.choice([x0 - 60.0, x1 + 10.0]), rng.uniform(y0 - 30.0, y1 + 30.0)])
        else:
            centre = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        traffic = random_traffic(rng, centre, 60)
        diffs.append(single_vs_render(rast, centre, random_angle(rng, k), 4.6, 1.8, traffic))
    assert_close(diffs, 60 * 4 * ROWS * COLS)


def test_render_single_static_channels_match_float64_sampling(i80):
    _, rast = i80
    smap = rast.static_map
    exact = StaticMap(smap.channels.double(), smap.origin, smap.cell)
    rng = np.random.default_rng(16)
    x0, x1, y0, y1 = smap.bounds
    differ = 0
    for k in range(40):
        c = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        angle = random_angle(rng, k)
        h = np.array([math.cos(angle), math.sin(angle)])
        ref = to_uint8(render_static(exact, torch.tensor(c[None]), torch.tensor(h[None]))[0]).numpy()
        fast = rast.render_single(c, h, 4.6, 1.8, np.zeros((0, 6)))[[CH_LANES, CH_OFFROAD]]
        assert np.abs(fast.astype(int) - ref).max() <= 1
        differ += int((fast != ref).sum())
    assert differ <= 1e-4 * 40 * 2 * ROWS * COLS


def test_render_single_matches_render_for_odd_boxes_and_overlaps(i80):
    _, rast = i80
    c = (100.0, -5.0)
    cases = [
        # Motorcycles, thinner than the anti-aliasing ramp at 45 degrees.
        [box(110.0, -5.0, 0.0, 2.0, 0.7), box(90.0, -3.0, 0.8, 2.0, 0.7)],
        [box(105.0, -5.0, 0.3, 0.3, 0.2)],  # a box smaller than a pixel
        [box(108.0, -5.0), box(108.5, -4.9, 0.1), box(109.0, -5.1, -0.1)],  # overlapping: clamp at 255
        [box(100.0, -5.0, 0.0, 60.0, 2.6)],  # longer than the raster
        [box(136.5, -5.0), box(63.0, -5.0, 0.2), box(100.0, 2.9), box(100.0, -12.6, 0.4)],  # at the rims
    ]
    diffs = [single_vs_render(rast, c, angle, 4.6, 1.8, boxes) for boxes in cases for angle in (0.0, 0.035)]
    assert int(np.stack(diffs).max()) <= 1
    overlap = rast.render_single(np.array(c), np.array([1.0, 0.0]), 4.6, 1.8, np.array(cases[2]))
    assert int(overlap[CH_VEHICLES].max()) == 255


def test_render_single_culls_and_excludes_like_render():
    static, vehicles = jam_scene(seed=12)
    rast = Rasteriser(static)
    veh = vehicles.numpy().astype(np.float64)
    e = 150
    c, h = veh[e, :2], veh[e, 2:4]
    seen = rast.render_single(c, h, 4.6, 1.8, veh, exclude=e)
    # The cull is conservative: only the vehicles it keeps, or all of them, render the same.
    keep = select_neighbours(vehicles[e : e + 1, :2], vehicles[e : e + 1, 2:4], vehicles, [[e]])[1].numpy()
    assert np.array_equal(rast.render_single(c, h, 4.6, 1.8, veh[keep]), seen)
    # Exclusion formats agree; -1 means none; without the exclusion the ego sees itself.
    for ex in (np.int64(e), [e], np.array([e, -1])):
        assert np.array_equal(rast.render_single(c, h, 4.6, 1.8, veh, exclude=ex), seen)
    blind = rast.render_single(c, h, 4.6, 1.8, veh, exclude=-1)
    assert seen[CH_VEHICLES, 56:61, 11:13].max() == 0 and blind[CH_VEHICLES, 56:61, 11:13].min() == 255
    alone = rast.render_single(c, h, 4.6, 1.8, np.zeros((0, 6)))
    assert alone[CH_VEHICLES].max() == 0 and np.array_equal(alone[CH_LANES], seen[CH_LANES])
    with pytest.raises(ValueError, match="only 360 vehicles"):
        rast.render_single(c, h, 4.6, 1.8, veh, exclude=[3, 400])


def test_render_single_footprint_is_exact_and_follows_the_size():
    static, vehicles = jam_scene(seed=13)
    rast = Rasteriser(static)
    veh = vehicles.numpy()
    rng = np.random.default_rng(14)
    sizes = [(4.6, 1.8), (12.0, 2.5), (4.6, 1.8), *rng.uniform((0.3, 0.3), (30.0, 3.0), (20, 2))]
    for length, width in sizes:
        fast = rast.render_single(veh[60, :2], veh[60, 2:4], length, width, veh, 60)
        ref = to_uint8(render_ego(torch.tensor([float(length)]), torch.tensor([float(width)])))[0].numpy()
        # The full render's byte-ready footprint; to_uint8 of the float one agrees to one count.
        full = rast.render(vehicles[60:61, :2], vehicles[60:61, 2:4], torch.tensor([float(length)]),
                           torch.tensor([float(width)]), vehicles, exclude=[60])[0, CH_EGO].numpy()
        assert np.array_equal(fast[CH_EGO], full)
        assert np.abs(fast[CH_EGO].astype(int) - ref).max() <= 1


def test_render_single_rejects_bad_input():
    static, vehicles = jam_scene(seed=15)
    rast = Rasteriser(static)
    veh = vehicles.numpy()
    c, h = veh[10, :2], veh[10, 2:4]
    with pytest.raises(ValueError, match="unit vector"):
        rast.render_single(c, np.array([2.0, 0.0]), 4.6, 1.8, veh)
    with pytest.raises(ValueError, match="centre and heading must be"):
        rast.render_single(np.zeros(3), h, 4.6, 1.8, veh)
    with pytest.raises(ValueError, match="length and width"):
        rast.render_single(c, h, 0.0, 1.8, veh)
    with pytest.raises(ValueError, match="vehicles must be"):
        rast.render_single(c, h, 4.6, 1.8, veh[:, :5])
    bad = veh.copy()
    bad[7, 0] = np.nan
    with pytest.raises(ValueError, match="row 7: NaN"):
        rast.render_single(c, h, 4.6, 1.8, bad)
    bad = veh.copy()
    bad[8, 2:4] = (0.5, 0.5)
    with pytest.raises(ValueError, match="row 8: headings must be unit"):
        rast.render_single(c, h, 4.6, 1.8, bad)
    bad = veh.copy()
    bad[9, 5] = -1.0
    with pytest.raises(ValueError, match="row 9: length and width"):
        rast.render_single(c, h, 4.6, 1.8, bad)
    with pytest.raises(ValueError, match="integer vehicle indices"):
        rast.render_single(c, h, 4.6, 1.8, veh, exclude=[1.5])


# ------------------------------------------------------------------------------- bad input


def test_bad_input_is_rejected_with_a_clear_message():
    with pytest.raises(ValueError, match="unit vectors"):
        render_vehicles(torch.zeros(1, 2), torch.tensor([[2.0, 0.0]]), torch.tensor([[box(5, 0)]]))
    with pytest.raises(ValueError, match="6 columns"):
        render_vehicles(torch.zeros(1, 2), torch.tensor([[1.0, 0.0]]), torch.zeros(1, 1, 5))
    with pytest.raises(ValueError, match="length and width"):
        render_vehicles(torch.zeros(1, 2), torch.tensor([[1.0, 0.0]]),
                        torch.tensor([[box(5, 0, 0.0, 0.0, 1.8)]]))
    with pytest.raises(ValueError, match="NaN"):
        render_vehicles(torch.zeros(1, 2), torch.tensor([[1.0, 0.0]]),
                        torch.tensor([[box(float("nan"), 0)]]))
