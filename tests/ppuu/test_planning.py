"""Environment predictors and the DFM-KM MPC controller on a small synthetic road."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from ppuu.observation import Neighbours, Observation
from ppuu.planning import (
    ConstantVelocityPredictor,
    DfmKmMpcController,
    OraclePredictor,
    reference_trajectory,
)
from ppuu.raster_spec import CH_VEHICLES
from ppuu.static_map import straight_road


@pytest.fixture(scope="module")
def road():
    """Three 3.7 m lanes along x in [-50, 400] m, y in [-11.1, 0]."""
    return straight_road(lanes=3, x_range=(-50.0, 400.0))


def _obs(speed=20.0, lead_gap=None, lead_speed=0.0):
    st = np.zeros((1, 20, 5), dtype=np.float32)
    st[0, :, 0], st[0, :, 1], st[0, :, 2], st[0, :, 4] = 50.0, -5.55, 1.0, speed
    centre = 50.0 + 2.25
    m = 0 if lead_gap is None else 1
    c = np.array([[[centre + 4.5 + lead_gap if m else 0.0, -5.55]]])[:, :m]
    nb = Neighbours(c, np.tile([1.0, 0.0], (1, m, 1)), np.full((1, m), lead_speed), np.full((1, m), 4.5),
                    np.full((1, m), 1.8), np.ones((1, m), dtype=bool))
    return Observation(np.zeros((1, 20, 4, 117, 24), np.uint8), st, np.array([4.5]), np.array([1.8]),
                       np.zeros(1), np.array([[1.0, 0.0]]), nb)


def test_reference_is_the_zero_action_rollout():
    ref = reference_trajectory(torch.tensor([[0.0, 0.0, 1.0, 0.0, 10.0]], dtype=torch.float64), 30)
    assert ref.shape == (1, 30, 5) and torch.allclose(ref[0, -1, 0], torch.tensor(30.0, dtype=torch.float64))


def test_constant_velocity_prediction_moves_cars_at_their_speed(road):
    # A car 20 m ahead at 10 m/s, ego at 20 m/s: in the ego-centred frames it comes 1 m closer per step.
    ref, frames = ConstantVelocityPredictor(road).predict(_obs(lead_gap=20.0, lead_speed=10.0), 30)
    assert frames.shape == (1, 30, 3, 117, 24)
    rows = [(frames[0, t, CH_VEHICLES].sum(1) > 0.5).nonzero().flatten().float().mean() for t in (0, 9)]
    # 9 steps later the car is 9 m (~14.6 px) closer to the ego centre (row 58.5).
    assert float(rows[1] - rows[0]) == pytest.approx(9.0 / 0.617, abs=1.0)
    assert frames[0, :, 0].max() > 0.4  # lane markings rendered


def test_oracle_uses_the_given_future_and_refuses_without(road):
    obs = _obs(lead_gap=20.0, lead_speed=10.0)
    with pytest.raises(ValueError, match="oracle"):
        OraclePredictor(road).predict(obs, 30)
    nb = obs.neighbours
    T = 30
    fut = Neighbours(np.repeat(nb.centre[:, None], T, 1), np.repeat(nb.heading[:, None], T, 1),
                     np.repeat(nb.speed[:, None], T, 1), np.repeat(nb.length[:, None], T, 1),
                     np.repeat(nb.width[:, None], T, 1), np.repeat(nb.valid[:, None], T, 1))
    _, frames = OraclePredictor(road).predict(replace(obs, oracle_future=fut), T)
    # The oracle car stands still in the world: it approaches 2 m per step in the ego frame.
    rows = [(frames[0, t, CH_VEHICLES].sum(1) > 0.5).nonzero().flatten().float().mean() for t in (0, 9)]
    assert float(rows[1] - rows[0]) == pytest.approx(18.0 / 0.617, abs=1.0)


def test_mpc_brakes_for_a_stopped_car_and_keeps_going_on_a_free_road(road):
    ctrl = DfmKmMpcController(ConstantVelocityPredictor(road))
    ctrl.reset(1)
    brake = ctrl.act(_obs(lead_gap=60.0, lead_speed=0.0))  # 20 m/s: a stop needs 3.3 m/s2
    ctrl.reset(1)
    free = ctrl.act(_obs())
    assert brake[0, 0] < -1.0
    assert free[0, 0] > -0.5 and abs(free[0, 1]) < 0.05
    assert ctrl.timings.calls == 2 and ctrl.timings.optimise_ms > 0


def test_mpc_is_deterministic(road):
    a = DfmKmMpcController(ConstantVelocityPredictor(road)).act(_obs(lead_gap=25.0, lead_speed=5.0))
    b = DfmKmMpcController(ConstantVelocityPredictor(road)).act(_obs(lead_gap=25.0, lead_speed=5.0))
    assert np.array_equal(a, b)
