"""Baseline controllers on constructed observations."""

from __future__ import annotations

import numpy as np
import pytest

from ppuu.controllers import (
    ExpertController,
    IdmController,
    KeepLaneController,
    leaders,
    make_controller,
)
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
