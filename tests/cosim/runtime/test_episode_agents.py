"""The ego as a row of the agent arrays: one judge, one neighbour search, one render call, the step clock."""

from __future__ import annotations

import numpy as np
import pytest

from cosim.runtime.episode import SUCCESS_X, Episode, EpisodeConfig, StepClock, StepTimings, neighbours
from cosim.runtime.results import EpisodeKey
from cosim.sim.sumo import VehicleStates
from cosim.sim.traffic.controlled import AgentGroup
from cosim.sim.traffic.log import AgentLog
from ppuu.control.baselines import IdmController
from ppuu.observation import CONTEXT, FRONT, REAR, shift

SLOT = "0500-0515"
LANE_Y = -5.55
"""A lane centre of the bundled net [m] (tests/cosim/runtime/test_agents.py drives straight along it)."""


class _NoSumo:
    """The judge asks the session for SUMO's own collision list only."""

    def collisions(self):
        return []


def _log(x: float, y: float = LANE_Y, v: float = 10.0, n: int = 40) -> AgentLog:
    xs = x + v * 0.1 * np.arange(n)
    states = np.column_stack([xs, np.full(n, y), np.ones(n), np.zeros(n), np.full(n, v)])
    return AgentLog(-1, 1, states, np.zeros((n - 1, 2)))


def _group(name: str, rears: list[tuple[str, float, float]], acting: bool = True) -> AgentGroup:
    """A group (no SUMO) whose agents stand at the given rear centres, heading +x, 4.5 x 1.8 m."""
    g = AgentGroup(name, None, IdmController() if name != "ego" else None)
    for sid, x, y in rears:
        g.add(sid, _log(x, y), 1, 4.5, 1.8)
    if acting:
        g.age[: g.n] = CONTEXT
        g.k = g.n
    return g


def _episode(world) -> Episode:
    vid = int(world.episode_vehicles(SLOT)[0])
    key = EpisodeKey(SLOT, vid, "idm", "idm", 0, int(world.log(SLOT).track(vid).frames[0]))
    return Episode(world, key, IdmController(), EpisodeConfig())


def test_one_judge_for_the_ego_and_traffic(world):
    """One pass judges every acting agent: a traffic car touching the ego is the ego's crash (it stays),
    two traffic cars touching each other both leave and count once, one off the road leaves and counts;
    the ego's crash names the car it hit."""
    assert world.roadmap.contains(np.array([[150.0, LANE_Y], [300.0, LANE_Y]])).all()
    ep = _episode(world)
    ego = _group("ego", [("ego", 150.0, LANE_Y)])
    traffic = _group("idm", [("touches-ego", 154.0, LANE_Y), ("a", 250.0, LANE_Y), ("b", 253.0, LANE_Y),
                             ("off", 300.0, 80.0), ("fine", 350.0, LANE_Y)])
    agents = [ego, traffic]
    everyone, offsets = ep._everyone([], agents)
    assert offsets == [len(everyone) - 1, 0] and everyone.ids[-1] == "ego"  # the ego is the last row
    outcome, removed = ep.judge.step(agents, everyone, offsets, _NoSumo(), frame=5)
    assert outcome == "collision" and ep.judge.collision == ("ahead", "touches-ego")
    assert removed and sorted(traffic.ids) == ["fine", "touches-ego"]
    assert ep.judge.traffic_collisions == 1 and ep.judge.traffic_off_road == 1
    assert [e[:3] for e in ep.traffic_events] == [(5, "collision", ("a", "b")), (5, "off_road", "off")]


def test_the_ego_is_judged_from_its_take_over_only(world):
    """Before the ego acts (its log context) it is no agent of the judge; traffic is judged as ever."""
    ep = _episode(world)
    ego = _group("ego", [("ego", 150.0, LANE_Y)], acting=False)
    traffic = _group("idm", [("touches-ego", 154.0, LANE_Y)])
    everyone, offsets = ep._everyone([], [ego, traffic])
    assert ep.judge.step([ego, traffic], everyone, offsets, _NoSumo(), frame=5) == (None, False)
    assert traffic.ids == ["touches-ego"] and ep.judge.traffic_collisions == 0


def test_success_is_the_ego_front_past_the_line(world):
    ep = _episode(world)  # strict protocol, default config: the line is SUCCESS_X
    line = SUCCESS_X
    ego = _group("ego", [("ego", line - 4.5 + 0.01, LANE_Y)])
    front = shift(ego.state[0, :2], ego.state[0, 2:4], ego.length[0], REAR, FRONT)
    assert front[0] >= line
    everyone, offsets = ep._everyone([], [ego])
    assert ep.judge.step([ego], everyone, offsets, _NoSumo(), frame=5) == ("success", False)


def _states(ids, fronts) -> VehicleStates:
    n = len(ids)
    return VehicleStates(tuple(ids), np.asarray(fronts, dtype=float), np.tile([1.0, 0.0], (n, 1)),
                         np.arange(n, dtype=float), np.zeros(n), np.full(n, 4.0), np.full(n, 2.0), ("",) * n)


def test_one_neighbour_search_keeps_index_order_and_skips_the_agent_itself():
    everyone = _states(["p", "q", "far", "me"], [[12.0, 0.0], [-30.0, 3.0], [200.0, 0.0], [2.0, 0.0]])
    nb, index = neighbours(everyone.centre[[3]], np.array([3]), everyone)
    assert index.tolist() == [[0, 1]] and nb.valid.all()
    assert np.array_equal(nb.centre[0], everyone.centre[[0, 1]])
    assert np.array_equal(nb.speed[0], everyone.speed[[0, 1]])
    # Two agents: padded to the larger count, each without itself.
    nb, index = neighbours(everyone.centre[[0, 3]], np.array([0, 3]), everyone, radius=20.0)
    assert nb.valid.tolist() == [[True], [True]] and index.tolist() == [[3], [0]]


def test_neighbours_of_one_agent_are_those_of_the_batched_search():
    """One agent (the replay step's ego) skips the sort; its neighbours are the batched search's row."""
    rng = np.random.default_rng(7)
    n = 80
    everyone = _states([str(i) for i in range(n)], rng.uniform([0, -20], [300, 0], (n, 2)))
    for i in range(0, n, 7):
        one, one_index = neighbours(everyone.centre[[i]], np.array([i]), everyone)
        both, both_index = neighbours(everyone.centre[[i, (i + 1) % n]], np.array([i, (i + 1) % n]), everyone)
        m = one.valid.shape[1]
        assert both.valid[0, :m].all() and not both.valid[0, m:].any()
        assert np.array_equal(one_index[0], both_index[0, :m])
        for f in ("centre", "heading", "speed", "length", "width"):
            assert np.array_equal(getattr(one, f)[0], getattr(both, f)[0, :m])


def test_one_render_call_single_path_leaves_the_agent_out_of_its_own_view(world):
    """n = 1 takes the NumPy path; excluding the agent's own row equals rendering among the others."""
    log = world.log(SLOT)
    rows = log.at(log.first_frame + 300)
    others = VehicleStates(tuple(rows.sumo_id.tolist()), rows.front, rows.heading, rows.speed,
                           np.zeros(len(rows.front)), rows.length, rows.width, ("",) * len(rows.front))
    me = 5
    centre, heading = others.centre[me], others.heading[me]
    length, width = float(others.length[me]), float(others.width[me])
    own = world.renderer.render(centre[None], heading[None], np.array([length]), np.array([width]), others,
                                exclude=np.array([me]))
    keep = np.arange(len(others)) != me
    rest = VehicleStates(tuple(np.array(others.ids)[keep].tolist()), others.front[keep], others.heading[keep],
                         others.speed[keep], others.accel[keep], others.length[keep], others.width[keep],
                         ("",) * int(keep.sum()))
    h = heading / np.hypot(*heading)
    boxes = np.column_stack([rest.centre, rest.heading, rest.length, rest.width])
    ref = world.renderer.rasteriser.render_single(centre, h, length, width, boxes)
    assert own.shape == (1, 4, 117, 24) and np.array_equal(own[0], ref)
    size = (np.array([length]), np.array([width]))
    with_me = world.renderer.render(centre[None], heading[None], *size, others)
    assert not np.array_equal(with_me[0], ref)  # its own box would be drawn as a vehicle


def test_observed_states_are_copies_not_views_of_the_agent_rows():
    """A `VehicleStates` read from a group stays what it was when rows later move or step."""
    g = _group("idm", [("a", 100.0, LANE_Y), ("b", 200.0, LANE_Y)])
    seen = g.observe()
    before = (seen.front.copy(), seen.heading.copy(), seen.speed.copy())
    g.state[:2, 2:4] = [[0.0, 1.0], [0.0, 1.0]]
    g.state[:2, 4] = 0.0
    g._swap(0, 1)
    assert all(np.array_equal(a, b) for a, b in zip(before, (seen.front, seen.heading, seen.speed),
                                                      strict=True))


def test_step_clock_adds_its_blocks_to_the_timings():
    clock = StepClock()
    with clock("judge"):
        sum(range(1000))
    with clock("judge"):
        pass
    with clock("render"):
        pass
    assert clock.parts["judge"] > 0 and clock.parts["advance"] == 0.0
    t = StepTimings()
    clock.commit(t)
    clock.commit(t)
    assert t.steps == 2 and t.judge == pytest.approx(2 * clock.parts["judge"])
    assert clock.elapsed_ms() >= clock.parts["judge"]


def test_log_view_gives_the_rows_of_its_vehicles(world):
    log = world.log(SLOT)
    ids = np.array(sorted(log.tracks)[::3], dtype=np.int64)
    view = log.view(ids)
    for frame in (log.first_frame, log.first_frame + 123, log.last_frame, log.last_frame + 5):
        a, b = view.at(frame), log.at(frame, ids)
        for f in ("vehicle_id", "front", "heading", "speed", "length", "width", "first", "angle", "sumo_id",
                  "last"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), (frame, f)
