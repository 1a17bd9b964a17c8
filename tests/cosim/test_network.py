"""The I-80 net: committed build, lane geometry and connectivity, and RoadMap's point queries."""

from __future__ import annotations

import time

import numpy as np
import pytest
import sumolib
from matplotlib.path import Path as MplPath

from cosim.network import (
    DEFAULT_NET,
    HOV_NET,
    I80_DIR,
    LANE_WIDTH,
    NetworkError,
    RoadMap,
    build_network,
    strip_generated_header,
)

MAINLINE_EDGES = ("up", "main1", "main2", "down")


@pytest.fixture(scope="module")
def net():
    return sumolib.net.readNet(str(DEFAULT_NET), withInternal=True)


@pytest.fixture(scope="module")
def roadmap():
    return RoadMap.default()


# -- the committed nets ----------------------------------------------------------------------------


@pytest.mark.parametrize("hov,committed", [(False, DEFAULT_NET), (True, HOV_NET)])
def test_rebuild_equals_committed_net(tmp_path, hov, committed):
    out = build_network(I80_DIR, tmp_path / committed.name, hov=hov)
    rebuilt = strip_generated_header(out.read_text())
    assert "generated on" not in rebuilt and "<netconvertConfiguration" not in rebuilt
    assert rebuilt == strip_generated_header(committed.read_text()), (
        f"{committed} is stale: run `python scripts/make_dataset.py build-net`"
    )


def test_build_reports_missing_sources(tmp_path):
    with pytest.raises(NetworkError, match="i80.nod.xml"):
        build_network(tmp_path, tmp_path / "x.net.xml")
    assert not (tmp_path / "x.net.xml").exists()


# -- geometry and connectivity (read independently with sumolib) -----------------------------------


def test_lane_counts_widths_and_centres(net):
    for eid in MAINLINE_EDGES:
        lanes = net.getEdge(eid).getLanes()
        assert len(lanes) == 6, eid
        for lane in lanes:
            ngsim = 6 - lane.getIndex()
            assert lane.getWidth() == pytest.approx(3.7)
            ys = [p[1] for p in lane.getShape()]
            assert ys == pytest.approx([-1.85 - 3.7 * (ngsim - 1)] * len(ys), abs=0.01), lane.getID()
    aux = net.getEdge("aux").getLanes()
    assert len(aux) == 7
    assert [p[1] for p in aux[0].getShape()] == pytest.approx([-24.05, -24.05], abs=0.01)
    for lane in aux[1:]:
        assert lane.getShape()[0][1] == pytest.approx(-1.85 - 3.7 * (6 - lane.getIndex()), abs=0.01)
    assert net.getEdge("ramp").getLaneNumber() == 1


def test_study_area_extent(net, roadmap):
    assert net.getNode("n_entry").getCoord()[0] == 0.0
    assert net.getNode("n_exit").getCoord()[0] == 503.0
    assert roadmap.x_range == (0.0, 503.0)
    xmin, ymin, xmax, ymax = roadmap.bounds
    assert xmin < -100 and xmax > 503 + 100  # buffers up- and downstream
    assert ymax == pytest.approx(0.0) and ymin < -25.9


def test_ramp_feeds_aux_lane_which_is_dropped(net):
    ramp = net.getLane("ramp_0")
    assert [c.getToLane().getID() for c in ramp.getOutgoing()] == ["aux_0"]
    assert net.getLane("aux_0").getOutgoing() == []  # lane drop: no successor
    assert {inc.getID() for inc in net.getLane("aux_0").getIncoming()} == {"ramp_0", ":n_gore_0_0"}
    # No mainline lane leads into the auxiliary lane.
    for i in range(6):
        targets = [c.getToLane().getID() for c in net.getLane(f"main1_{i}").getOutgoing()]
        assert targets == [f"aux_{i + 1}"]


def test_mainline_lanes_continue_from_up_to_down(net, roadmap):
    for i in range(6):
        lane = net.getLane(f"up_{i}")
        path = [lane.getID()]
        while lane.getOutgoing():
            (conn,) = lane.getOutgoing()
            lane = conn.getToLane()
            path.append(lane.getID())
        assert [p.split("_")[0] for p in path] == ["up", "main1", "aux", "main2", "down"]
        assert {roadmap.sumo_lane_to_ngsim(p) for p in path} == {6 - i}


# -- RoadMap ---------------------------------------------------------------------------------------


def test_roadmap_lanes_match_sumolib(net, roadmap):
    assert len(roadmap.lanes) == len([ln for e in net.getEdges(withInternal=True) for ln in e.getLanes()])
    for info in roadmap.lanes:
        lane = net.getLane(info.sumo_id)
        np.testing.assert_allclose(info.centre, np.array(lane.getShape())[:, :2])
        assert info.width == lane.getWidth() and info.internal == info.sumo_id.startswith(":")
        assert not info.centre.flags.writeable


def test_lane_id_mapping(roadmap):
    assert roadmap.sumo_lane_to_ngsim("main1_5") == 1
    assert roadmap.sumo_lane_to_ngsim("main2_0") == 6
    assert roadmap.sumo_lane_to_ngsim("aux_6") == 1
    assert roadmap.sumo_lane_to_ngsim("aux_0") == 7
    assert roadmap.sumo_lane_to_ngsim("ramp_0") == 7
    assert roadmap.sumo_lane_to_ngsim(":n_gore_0_0") == 7
    assert roadmap.sumo_lane_to_ngsim(":n_gore_1_0") == 6
    assert roadmap.sumo_lane_to_ngsim(":n_drop_0_5") == 1
    assert roadmap.ngsim_to_sumo_lane(100.0, 1) == "main1_5"
    assert roadmap.ngsim_to_sumo_lane(200.0, 7) == "aux_0"
    assert roadmap.ngsim_to_sumo_lane(50.0, 7) == "ramp_0"
    assert roadmap.ngsim_to_sumo_lane(138.49, 3) == "main1_3"  # a seam: the normal lane wins
    assert roadmap.ngsim_to_sumo_lane(140.0, 2) == ":n_gore_1_4"
    assert roadmap.ngsim_to_sumo_lane(-10.0, 6) == "up_0"
    with pytest.raises(NetworkError, match="no NGSIM lane 7 at x = 300"):
        roadmap.ngsim_to_sumo_lane(300.0, 7)
    with pytest.raises(NetworkError, match="no lane 'nope'"):
        roadmap.sumo_lane_to_ngsim("nope")


@pytest.mark.parametrize(
    "point,lane,offset",
    [
        ((10.0, -1.85), 1, 0.0),      # lane 1 centre
        ((10.0, -1.0), 1, 0.85),      # left of lane 1's centre
        ((10.0, -3.6), 1, -1.75),
        ((10.0, -3.8), 2, 1.75),
        ((300.0, -20.35), 6, 0.0),
        ((300.0, -22.1), 6, -1.75),
        ((200.0, -24.05), 7, 0.0),    # auxiliary lane
        ((200.0, -25.5), 7, -1.45),
        ((50.0, -27.13), 7, 0.0),     # on the ramp, before the gore (centre y at x=50: -27.13)
        ((140.0, -9.25), 3, 0.0),     # inside the gore junction
        ((250.0, -1.85), 1, 0.0),     # inside the lane-drop junction
        ((-100.0, -12.95), 4, 0.0),   # upstream buffer
        ((600.0, -5.55), 2, 0.0),     # downstream buffer
    ],
)
def test_locate_hand_picked_on_road(roadmap, point, lane, offset):
    k, off, on = roadmap.locate(np.array([point]))
    assert on[0] and k[0] == lane
    assert off[0] == pytest.approx(offset, abs=0.02)


@pytest.mark.parametrize(
    "point",
    [
        (10.0, 0.1),       # left of the road
        (10.0, -22.4),     # right of lane 6 before the gore (gore area, x in [0, 140])
        (100.0, -23.4),    # gore: between lane 6 and the ramp
        (248.0, -24.05),   # past the lane drop where lane 7 was
        (300.0, -24.05),
        (200.0, -26.0),    # right of the auxiliary lane
        (700.0, -5.0),     # past the end of the net
    ],
)
def test_locate_hand_picked_off_road(roadmap, point):
    k, off, on = roadmap.locate(np.array([point]))
    assert not on[0] and k[0] == 0 and np.isnan(off[0])
    assert not roadmap.contains(np.array([point]))[0]


def test_locate_agrees_with_sumolib_lane_shapes(net, roadmap):
    """Points across every normal lane, taken from sumolib's own shapes, locate to that lane."""
    rng = np.random.default_rng(0)
    for edge in net.getEdges(withInternal=False):
        for lane in edge.getLanes():
            shape = lane.getShape()
            expect = roadmap.sumo_lane_to_ngsim(lane.getID())
            for _ in range(20):
                pos = rng.uniform(0.5, lane.getLength() - 0.5)
                lat = rng.uniform(-1.7, 1.7)
                x, y = sumolib.geomhelper.positionAtShapeOffset(shape, pos)
                # Shift laterally along the lane's left normal at that point.
                x2, y2 = sumolib.geomhelper.positionAtShapeOffset(shape, pos + 0.01)
                t = np.array([x2 - x, y2 - y]) / np.hypot(x2 - x, y2 - y)
                p = np.array([[x, y]]) + lat * np.array([-t[1], t[0]])
                k, off, on = roadmap.locate(p)
                assert on[0] and k[0] == expect, (lane.getID(), pos, lat)
                assert off[0] == pytest.approx(lat, abs=0.01)
                assert roadmap.locate_lanes(p)[0] == lane.getID()


def test_mainline_follows_the_y_rule(roadmap):
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(-240, 640, 5000), rng.uniform(-22.19, -0.01, 5000)], axis=1)
    k, off, on = roadmap.locate(pts)
    assert on.all()
    np.testing.assert_array_equal(k, np.ceil(-pts[:, 1] / LANE_WIDTH).astype(int))
    np.testing.assert_allclose(off, pts[:, 1] - (-1.85 - 3.7 * (k - 1)), atol=1e-9)


def test_contains_equals_union_of_drivable_polygons(roadmap):
    rng = np.random.default_rng(2)
    pts = np.stack([rng.uniform(-260, 660, 20000), rng.uniform(-42, 2, 20000)], axis=1)
    inside = np.zeros(len(pts), dtype=bool)
    for poly in roadmap.drivable:
        inside |= MplPath(poly).contains_points(pts)
    got = roadmap.contains(pts)
    # Points within 1 mm of a polygon edge may go either way in matplotlib's test.
    disagree = np.flatnonzero(got != inside)
    assert len(disagree) <= 2, pts[disagree]
    np.testing.assert_array_equal(roadmap.locate(pts)[2], got)
    assert 0.2 < got.mean() < 0.8  # the sample exercises both sides


def test_locate_is_fast(roadmap):
    rng = np.random.default_rng(3)
    pts = np.stack([rng.uniform(0, 503, 300), rng.uniform(-26, 0, 300)], axis=1)
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        roadmap.locate(pts)
        best = min(best, time.perf_counter() - t0)
    assert best / len(pts) < 20e-6, f"{best / len(pts) * 1e6:.1f} us per point"


def test_markings(roadmap):
    solid = [m.points for m in roadmap.markings if m.kind == "solid"]
    dashed = [m.points for m in roadmap.markings if m.kind == "dashed"]
    assert {m.kind for m in roadmap.markings} == {"solid", "dashed"}

    def line_at(lines, y, x0, x1):
        return any(
            np.allclose(p[:, 1], y, atol=0.01) and p[0, 0] <= x0 + 0.01 and p[-1, 0] >= x1 - 0.01
            for p in lines
        )

    assert line_at(solid, 0.0, -250, 653)  # left road edge, continuous across junctions
    for k in range(1, 6):  # lane lines, including HOV | lane 2
        assert line_at(dashed, -3.7 * k, -250, 653), k
    assert line_at(solid, -22.2, -250, 141.49)  # lane 6's right edge along the gore
    assert line_at(dashed, -22.2, 141.49, 246)  # auxiliary lane | lane 6
    assert line_at(solid, -22.2, 246, 653)  # right road edge after the drop
    # The ramp's left border (the gore's other edge) is solid and meets y = -22.2 at the gore.
    ramp_left = [p for p in solid if p[0, 1] < -30 and p[0, 0] < -200 and abs(p[-1, 1] + 22.2) < 0.06]
    assert len(ramp_left) == 1
    # Every marking lies on a lane border: 1 cm beside it (on one side at least) is a lane, 1.84 m
    # from that lane's centre.
    for m in roadmap.markings:
        seg = np.linspace(0, 1, 50)[:, None]
        pieces = zip(m.points[:-1], m.points[1:], strict=True)
        pts = np.concatenate([a + seg * (b - a) for a, b in pieces])
        pts = pts[(pts[:, 0] > -249) & (pts[:, 0] < 652)]
        found = np.zeros(len(pts), dtype=bool)
        for dy in (0.01, -0.01):
            _, off, on = roadmap.locate(pts + [0.0, dy])
            found |= on & np.isclose(np.abs(off), 1.84, atol=0.06)
        assert found.all(), pts[~found][:3]


def test_hov_variant_restricts_lane_1():
    hov = RoadMap.load(HOV_NET)
    restricted = {lane.sumo_id for lane in hov.lanes if lane.allow_hov_only}
    assert {"up_5", "main1_5", "aux_6", "main2_5", "down_5", ":n_gore_1_5"} <= restricted
    assert all(hov.lane(s).ngsim_lane == 1 for s in restricted)
    assert not any(lane.allow_hov_only for lane in RoadMap.default().lanes)


def test_default_is_cached_and_errors_are_clear(tmp_path):
    assert RoadMap.default() is RoadMap.default()
    with pytest.raises(NetworkError, match="no such net file"):
        RoadMap.load(tmp_path / "missing.net.xml")
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id='a'")
    with pytest.raises(NetworkError, match="not a readable SUMO net"):
        RoadMap.load(bad)
    # A missing or truncated net is bad input: one line naming the file and how to rebuild the nets.
    from cosim.errors import InputError

    data = DEFAULT_NET.read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    for path in (bad, tmp_path / "missing.net.xml"):
        with pytest.raises(InputError) as info:
            RoadMap.load(path)
        assert "\n" not in str(info.value) and str(path.name) in str(info.value)
        assert "python scripts/make_dataset.py build-net" in str(info.value)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        RoadMap.default().locate(np.zeros((3, 3)))


def test_lane_frame_gives_offset_and_lane_direction():
    rm = RoadMap.default()
    offset, direction = rm.lane_frame(np.array([[100.0, -12.95 + 0.4], [50.0, -27.4], [100.0, 5.0]]))
    assert offset[0] == pytest.approx(0.4) and np.allclose(direction[0], [1.0, 0.0])
    # On the ramp the lane climbs towards the mainline (+y) at its slope (about 0.034).
    assert 0.02 < direction[1, 1] < 0.05 and abs(np.linalg.norm(direction[1]) - 1) < 1e-9
    assert offset[2] == 0.0 and np.allclose(direction[2], [1.0, 0.0])  # off-road
