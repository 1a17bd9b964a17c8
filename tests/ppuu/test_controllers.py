"""Baseline controllers on constructed observations."""

from __future__ import annotations

import numpy as np
import pytest

from ppuu.control.baselines import ExpertController, IdmController, KeepLaneController, leaders
from ppuu.control.catalog import factory, make_controller
from ppuu.observation import Neighbours, Observation


def _obs(y_offset=0.0, theta=0.0, speed=20.0, others=()):
    """One ego at x=0 (rear), lane centre y=0, heading theta; others: (dx_centre, dy, speed)."""
    st = np.zeros((1, 20, 5), dtype=np.float32)
    st[0, :, 1] = y_offset
    st[0, :, 2], st[0, :, 3], st[0, :, 4] = np.cos(theta), np.sin(theta), speed
    m = len(others)
    c = np.array([[[2.25 + dx, dy] for dx, dy, _ in others]]).reshape(1, m, 2)
    nb = Neighbours(c, np.tile([1.0, 0.0], (1, m, 1)), np.array([[v for *_, v in others]]).reshape(1, m),
                    np.full((1, m), 4.5), np.full((1, m), 1.8), np.ones((1, m), dtype=bool))
    return Observation(np.zeros((1, 20, 4, 117, 24), np.uint8), st, np.array([4.5]), np.array([1.8]),
                       np.array([y_offset]), np.array([[1.0, 0.0]]), nb)


def test_keep_lane_steers_back_to_the_centre():
    left = KeepLaneController().act(_obs(y_offset=1.0))
    right = KeepLaneController().act(_obs(y_offset=-1.0))
    assert left[0, 0] == 0.0 and left[0, 1] < 0 < right[0, 1]  # a1 > 0 turns left
    aligned = KeepLaneController().act(_obs(theta=0.05))
    assert aligned[0, 1] < 0


def test_idm_finds_the_leader_in_its_lane():
    obs = _obs(others=[(20.0, 0.3, 10.0), (8.0, 3.7, 0.0), (-10.0, 0.0, 30.0)])
    gap, v = leaders(obs, IdmController().idm)
    assert gap[0] == pytest.approx(20.0 - 4.5) and v[0] == 10.0


def test_idm_brakes_for_a_slow_leader_and_cruises_on_a_free_road():
    brake = IdmController().act(_obs(others=[(12.0, 0.0, 0.0)]))
    free = IdmController().act(_obs(speed=15.0))
    assert brake[0, 0] < -3.0
    assert free[0, 0] > 0.5


def test_expert_returns_the_log_and_refuses_without_it():
    obs = _obs()
    with pytest.raises(ValueError, match="log"):
        ExpertController().act(obs)
    from dataclasses import replace

    assert np.array_equal(ExpertController().act(replace(obs, expert_action=np.array([[0.5, 0.01]]))),
                          [[0.5, 0.01]])


def test_registry():
    assert make_controller("idm").name == "idm"
    with pytest.raises(KeyError, match="available"):
        make_controller("nope")


def test_options_are_the_fields_of_the_declared_configs():
    from ppuu.control.base import config_fields, configure

    def configure_name(name, options):
        return configure(factory(name), options, name)

    fields = set(config_fields(IdmController))
    assert {"desired_speed", "omega", "idm.desired_speed", "lane.min_speed"} <= fields
    kw = configure_name("idm", {"desired_speed": "20", "lane.omega": "0.4"})
    assert kw["idm"].desired_speed == 20.0 and kw["lane"].omega == 0.4
    assert make_controller("idm", **kw).idm.desired_speed == 20.0
    mpc = configure_name("dfm-km-mpc", {"offroad_weight": "28.8", "iterations": "3", "warm_start": "true"})
    assert mpc["config"].cost.offroad_weight == 28.8 and mpc["config"].iterations == 3
    assert mpc["config"].warm_start is True
    for bad, match in [({"lr": "1"}, "unknown idm option"), ({"desired_speed": "inf"}, "finite"),
                       ({"desired_speed": "fast"}, "cannot read")]:
        with pytest.raises(ValueError, match=match):
            configure_name("idm", bad)
    with pytest.raises(ValueError, match="takes no options"):
        configure_name("expert", {"x": "1"})


def test_mpc_warm_start_plans_follow_agent_ids():
    """Per-agent state is keyed by id: reordering the agents, or a new agent joining, gives each agent
    the action it gets alone with its own history."""
    from dataclasses import replace

    from ppuu.control.dfm_km_mpc import DfmKmMpcController, make_dfm_km_mpc
    from ppuu.mpc import DfmKmMpcConfig
    from ppuu.static_map import straight_road

    road = straight_road(lanes=3, x_range=(-50.0, 400.0))
    cfg = replace(DfmKmMpcConfig(), warm_start=True, iterations=3)

    def two(oa, ob):
        cat = lambda f: np.concatenate([getattr(oa, f), getattr(ob, f)])  # noqa: E731
        nb = Neighbours(*(np.concatenate([getattr(oa.neighbours, f), getattr(ob.neighbours, f)])
                          for f in ("centre", "heading", "speed", "length", "width", "valid")))
        return Observation(cat("rasters"), cat("states"), cat("length"), cat("width"), cat("lane_offset"),
                           cat("lane_heading"), nb, ids=oa.ids + ob.ids)

    a = replace(_obs(speed=20.0, others=[(15.0, 0.0, 5.0)]), ids=("a",))
    b = replace(_obs(speed=10.0, y_offset=0.5, others=[(15.0, 0.0, 5.0)]), ids=("b",))
    # Alone: each agent's two consecutive actions.
    alone = {}
    for o in (a, b):
        c = DfmKmMpcController(make_dfm_km_mpc(road).predictor, cfg)
        alone[o.ids[0]] = [c.act(o)[0], c.act(o)[0]]
    # Together, in either order, with b joining only at the second step.
    c = DfmKmMpcController(make_dfm_km_mpc(road).predictor, cfg)
    c.reset(("a",))
    first = c.act(a)
    c.reset(("b",))
    second = c.act(two(b, a))
    assert np.allclose(first[0], alone["a"][0])
    assert np.allclose(second[1], alone["a"][1], atol=1e-6)  # a's warm start followed it to row 1
    assert np.allclose(second[0], alone["b"][0], atol=1e-6)  # b is new: a cold start
    assert isinstance(c, DfmKmMpcController)


def test_one_conversion_between_reference_points():
    from ppuu.observation import CENTRE, FRONT, REAR, shift

    rear = np.array([[1.0, 2.0], [0.0, 0.0]])
    heading = np.array([[0.6, 0.8], [1.0, 0.0]])
    length = np.array([5.0, 4.0])
    front = shift(rear, heading, length, REAR, FRONT)
    assert np.allclose(front, [[4.0, 6.0], [4.0, 0.0]])
    assert np.allclose(shift(front, heading, length, FRONT, CENTRE), [[2.5, 4.0], [2.0, 0.0]])
    assert np.allclose(shift(front, heading, length, FRONT, REAR), rear)
    assert np.allclose(shift(rear[0], heading[0], 5.0, REAR, FRONT), front[0])  # one vehicle
