"""The static road map: lane markings (solid and dashed), off-road and their anti-aliasing as the
rasteriser samples them, seamless drivable polygons, configuration and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ppuu.raster import render_static
from ppuu.raster_spec import DEFAULT_SPEC
from ppuu.static_map import LaneMarking, MapConfig, StaticMap, straight_road

P = DEFAULT_SPEC.pixel
ROWS = DEFAULT_SPEC.rows
LANE = 3.7


def static_at(static, xy, angle=0.0):
    c = torch.tensor([xy], dtype=torch.float32)
    h = torch.tensor([[math.cos(angle), math.sin(angle)]], dtype=torch.float32)
    return render_static(static, c, h)[0]


def test_solid_line_reads_one_line_per_row_at_any_sub_pixel_offset():
    # Only the road's left edge (y = 0) is in view of an ego 1.85 m + delta from it.
    static = StaticMap.build([LaneMarking(np.array([[-100.0, 0.0], [400.0, 0.0]]))],
                             [np.array([[-100, -11.1], [400, -11.1], [400, 0], [-100, 0]])],
                             (-50.0, 250.0, -30.0, 20.0))
    sums = []
    for k in range(8):
        shift = k / 8 * P
        lanes = static_at(static, (100.0 + 0.37 * shift, -1.85 - shift))[0].double()
        sums.append(float(lanes.sum()))
        per_row = lanes.sum(1)
        assert torch.allclose(per_row, torch.ones(ROWS, dtype=torch.float64), atol=0.02)
        assert float(lanes.max(1).values.min()) >= 0.49  # never below half
        cols = torch.nonzero(lanes.sum(0) > 0.01).flatten()
        assert cols.min() >= 7 and cols.max() <= 10  # 1.85..2.47 m left: columns 7..9
    assert (max(sums) - min(sums)) / np.mean(sums) < 0.05
    centred = static_at(static, (100.0, -(11.5 - 8) * P))[0]  # the line on column 8's centre
    assert float(centred[:, 8].min()) > 0.95


def test_dashed_line_phase_and_longitudinal_shift_invariance():
    static = straight_road(lanes=2)
    # The dashed line at y = -3.7 between the lanes; an ego centred on it, facing +x at x = 60.
    ego_x = 60.0
    lanes = static_at(static, (ego_x, -LANE))[0].double()
    across = lanes[:, 11] + lanes[:, 12]  # the line straddles the centre columns
    f = DEFAULT_SPEC.pixel_offsets()[0].double()
    x = ego_x + f
    phase = torch.remainder(x, 12.0)
    assert float(across[(phase > 0.5) & (phase < 2.5)].min()) > 0.9
    assert float(across[(phase > 3.7) & (phase < 11.3)].max()) < 0.02
    sums = [float(static_at(static, (ego_x + k * P / 7, -LANE))[0].double().sum()) for k in range(7)]
    assert (max(sums) - min(sums)) / np.mean(sums) < 0.05


def test_offroad_is_on_the_side_of_the_road_edge():
    static = straight_road(lanes=3)
    left_lane = static_at(static, (100.0, -LANE / 2))[1]  # road edge 1.85 m to its left
    assert float(left_lane[:, :8].min()) > 0.99  # columns 0..7 lie beyond 2.47 m left
    assert float(left_lane[:, 10:].max()) < 1e-6
    right_lane = static_at(static, (100.0, -2.5 * LANE))[1]  # road edge 1.85 m to its right
    assert float(right_lane[:, 16:].min()) > 0.99
    assert float(right_lane[:, :14].max()) < 1e-6
    # Facing the other way, the same edge is on the ego's right.
    reversed_ = static_at(static, (100.0, -LANE / 2), math.pi)[1]
    assert torch.allclose(reversed_, left_lane.flip(0).flip(1), atol=1e-4)


def test_outside_the_bounds_is_offroad_without_markings():
    static = straight_road(lanes=3, x_range=(0.0, 100.0))
    beyond = static_at(static, (300.0, -LANE / 2))
    assert float(beyond[0].max()) == 0.0
    assert float(beyond[1].min()) == 1.0


def test_adjacent_drivable_polygons_leave_no_seam():
    # Three lanes as separate polygons, and the middle one split at x = 100.3 (a vertical shared
    # edge at a sub-cell position), in both orientations.
    lanes = [
        np.array([[-100, -LANE], [400, -LANE], [400, 0], [-100, 0]]),
        np.array([[-100, -2 * LANE], [-100, -LANE], [100.3, -LANE], [100.3, -2 * LANE]]),  # CW
        np.array([[100.3, -2 * LANE], [400, -2 * LANE], [400, -LANE], [100.3, -LANE]]),
        np.array([[-100, -3 * LANE], [400, -3 * LANE], [400, -2 * LANE], [-100, -2 * LANE]]),
    ]
    static = StaticMap.build([], lanes, (0.0, 200.0, -30.0, 15.0))
    off = static_at(static, (100.0, -1.5 * LANE))[1]
    assert float(off[:, 4:20].max()) < 1e-6
    one = StaticMap.build([], [np.array([[-100, -3 * LANE], [400, -3 * LANE], [400, 0], [-100, 0]])],
                          (0.0, 200.0, -30.0, 15.0))
    assert torch.allclose(static.channels, one.channels, atol=1e-6)


def test_offroad_edge_is_antialiased_and_shift_invariant():
    static = straight_road(lanes=3)
    sums = [float(static_at(static, (100.0, -LANE / 2 - k * P / 6))[1].double().sum())
            for k in range(6)]
    # Moving right (away from the edge) by delta hides delta / P off-road columns on every row.
    steps = np.diff(sums) / ROWS
    assert np.allclose(steps, -1 / 6, atol=0.01)


def test_lane_gain_and_width_are_configurable():
    cfg = MapConfig(line_width=0.1, line_gain=2.0)
    static = straight_road(lanes=2, dashed=False, config=cfg)
    lanes = static_at(static, (100.0, -LANE / 2))[0].double()
    # Each row holds three lines (y = 0, -3.7, -7.4) of area 0.1 * P times gain 2, per P^2 pixel.
    expected = torch.full((ROWS,), 3 * 2.0 * 0.1 / P, dtype=torch.float64)
    assert torch.allclose(lanes.sum(1), expected, atol=0.01)


def test_bad_map_input_is_rejected_with_a_clear_message():
    road = np.array([[0, -3.7], [100, -3.7], [100, 0], [0, 0]])
    ok = LaneMarking(np.array([[0.0, 0.0], [100.0, 0.0]]))
    with pytest.raises(ValueError, match=r"markings\[1\].*kind"):
        StaticMap.build([ok, (np.array([[0.0, 1.0], [5.0, 1.0]]), "dotted")], [road], (0, 100, -10, 5))
    with pytest.raises(ValueError, match=r"markings\[0\].*points"):
        StaticMap.build([LaneMarking(np.array([[0.0, 0.0]]))], [road], (0, 100, -10, 5))
    with pytest.raises(ValueError, match=r"drivable\[0\].*3 distinct"):
        StaticMap.build([ok], [np.array([[0, 0], [1, 1]])], (0, 100, -10, 5))
    with pytest.raises(ValueError, match="bounds"):
        StaticMap.build([ok], [road], (100, 0, -10, 5))
