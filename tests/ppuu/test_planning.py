"""Environment predictors and the DFM-KM MPC controller on a small synthetic road."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from ppuu.control.dfm_km_mpc import DfmKmMpcController
from ppuu.control.predictors import ConstantVelocityPredictor, OraclePredictor
from ppuu.kinematics import reference_trajectory
from ppuu.observation import Neighbours, Observation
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


# -- schedules (opt-in: re-plan / re-predict every k steps) ------------------------------------------


class _Recording:
    """A predictor that records the batch size and horizon of each call."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.label, self.needs_oracle = inner.label, False

    def predict(self, obs, horizon):
        self.calls.append((len(obs), horizon, obs.agent_ids()))
        return self.inner.predict(obs, horizon)


def _many(n, step=0):
    """n agents in the middle lane, 30 m apart, a stopped car 40 m ahead of each; `step` moves them."""
    parts = [_obs(speed=12.0 + i, lead_gap=40.0 - 2 * step, lead_speed=0.0) for i in range(n)]
    st = np.concatenate([p.states for p in parts])
    st[:, :, 0] += 30.0 * np.arange(n)[:, None] + 1.5 * step
    centre = np.concatenate([p.neighbours.centre for p in parts])
    centre[..., 0] += 30.0 * np.arange(n)[:, None]
    nbs = Neighbours(centre, *(np.concatenate([getattr(p.neighbours, f) for p in parts])
                               for f in ("heading", "speed", "length", "width", "valid")))
    return Observation(np.zeros((n, 20, 4, 117, 24), np.uint8), st, np.full(n, 4.5), np.full(n, 1.8),
                       np.zeros(n), np.tile([1.0, 0.0], (n, 1)), nbs, ids=tuple(f"v{i}" for i in range(n)))


def test_stagger_spreads_new_agents_over_the_phases_and_keeps_them():
    from ppuu.control.dfm_km_mpc import _Stagger

    s = _Stagger(4)
    ids = tuple(range(8))
    rows, old = s.due(ids)
    assert rows == list(range(8)) and old == {}
    due_at = {i: [0] for i in ids}
    for call in range(1, 13):
        rows, old = s.due(ids)
        assert len(rows) == 2  # 8 agents over 4 phases
        assert all(old[i] == call - due_at[i][-1] - 1 for i in rows)
        for i in rows:
            due_at[i].append(call)
    for i in ids:  # after its first, shortened period, every agent is due every 4th call
        assert np.all(np.diff(due_at[i][1:]) == 4) and due_at[i][1] <= 4
    s.forget([3])
    rows, _ = s.due(ids[:6])  # 3 is new again, 6 and 7 left
    assert 3 in rows and 6 not in s.age and 7 not in s.age


def test_replan_every_executes_the_stored_plan_between_plans(road):
    from ppuu.control.dfm_km_mpc import PlanSchedule, take

    pred = _Recording(ConstantVelocityPredictor(road))
    ctl = DfmKmMpcController(pred, schedule=PlanSchedule(replan_every=3))
    ref_ctl = DfmKmMpcController(ConstantVelocityPredictor(road))
    plans = {}
    for step in range(7):
        obs = _many(5, step)
        out = ctl.act(obs)
        due = [r for r, i in enumerate(obs.ids) if ctl._stagger.age[i] == 0]
        assert pred.calls[-1][2] == tuple(obs.ids[r] for r in due) and pred.calls[-1][1] == 30
        for r in due:  # a due agent's action is the default planner's on the same observation
            assert np.array_equal(out[r], ref_ctl.act(take(obs, [r]))[0])
            plans[obs.ids[r]] = ctl._plans[obs.ids[r]].clone()
        for r, i in enumerate(obs.ids):  # everyone executes its plan at its age
            assert np.array_equal(out[r], plans[i][ctl._stagger.age[i]].double().numpy())
    sizes = [c[0] for c in pred.calls]
    assert sizes[0] == 5 and all(s <= 2 for s in sizes[1:])  # 5 agents over 3 phases
    a = DfmKmMpcController(ConstantVelocityPredictor(road), schedule=PlanSchedule(replan_every=3))
    b = DfmKmMpcController(ConstantVelocityPredictor(road), schedule=PlanSchedule(replan_every=3))
    for step in range(4):
        assert np.array_equal(a.act(_many(5, step)), b.act(_many(5, step)))


def test_predict_every_optimises_every_step_on_the_shifted_prediction(road):
    from ppuu.control.dfm_km_mpc import PlanSchedule

    pred = _Recording(ConstantVelocityPredictor(road))
    ctl = DfmKmMpcController(pred, schedule=PlanSchedule(predict_every=3))
    first = _obs(lead_gap=30.0, lead_speed=5.0)
    ref, frames = ConstantVelocityPredictor(road).predict(first, 32)
    for a in range(3):
        obs = replace(first, states=first.states + np.float32(a * 1.9) * np.eye(5, dtype=np.float32)[0])
        out = ctl.act(obs)
        expect = ctl.mpc.plan(torch.from_numpy(obs.state.astype(np.float32)), ref[:, a: a + 30].float(),
                              frames[:, a: a + 30], torch.tensor([4.5]), torch.tensor([1.8])).first
        assert np.array_equal(out, expect.double().numpy())
    ctl.act(first)
    assert [c[:2] for c in pred.calls] == [(1, 32), (1, 32)]  # predicted at steps 0 and 3 only
    assert ctl.timings.calls == 4
    with pytest.raises(ValueError, match="at most one"):
        PlanSchedule(replan_every=2, predict_every=2)


def test_default_schedule_is_the_paper_s(road):
    from ppuu.control.dfm_km_mpc import PlanSchedule, make_dfm_km_mpc

    obs = _many(3, 1)
    a = DfmKmMpcController(ConstantVelocityPredictor(road)).act(obs)
    b = DfmKmMpcController(ConstantVelocityPredictor(road), schedule=PlanSchedule()).act(obs)
    assert np.array_equal(a, b)
    fast = make_dfm_km_mpc(road, schedule=PlanSchedule(replan_every=4))
    assert fast.schedule.replan_every == 4
    from ppuu.control.catalog import make_controller
    from ppuu.control.dfm_km_mpc import TrafficSchedule

    fast = make_controller("dfm-km-mpc-fast", static_map=road)
    assert fast.schedule.replan_every == TrafficSchedule().replan_every > 1 and fast.name == "dfm-km-mpc-fast"
