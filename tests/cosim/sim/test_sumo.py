"""SumoSession: pinned options, state arrays, clear errors, the one-libsumo-per-process guard."""

from __future__ import annotations

import numpy as np
import pytest

from cosim.errors import InputError
from cosim.sim.network import DEFAULT_NET
from cosim.sim.sumo import SumoConfig, SumoError, SumoSession, VehicleStates, pinned_options
from cosim.sim.traffic.base import install_routes_and_types


def test_pinned_options():
    opts = pinned_options(SumoConfig(seed=7))
    pairs = dict(zip(opts[::2], opts[1::2], strict=False))
    assert pairs["--step-length"] == "0.1" and pairs["--seed"] == "7"
    assert pairs["--time-to-teleport"] == "-1" and pairs["--collision.action"] == "warn"
    assert pairs["--collision.mingap-factor"] == "0" and pairs["--collision.check-junctions"] == "true"
    assert pairs["--lanechange.duration"] == "3.0" and "--random" not in opts
    sub = pinned_options(SumoConfig(sublane_resolution=0.8))
    assert "--lateral-resolution" in sub and "--lanechange.duration" not in sub


def _drive(session, n=20):
    install_routes_and_types(session)
    session.sim.vehicle.add("a", "main", typeID="car", depart="now", departLane="2", departSpeed="20")
    for _ in range(n):
        session.step()
    return session.read_state()


def test_state_arrays_in_the_world_frame():
    with SumoSession(DEFAULT_NET) as s:
        st = _drive(s)
        assert st.ids == ("a",) and st.front.shape == (1, 2)
        assert np.allclose(st.heading, [[1.0, 0.0]], atol=1e-6)
        assert st.lane_id[0].endswith("_2") and abs(st.front[0, 1] - (-12.95)) < 1e-6
        assert np.allclose(st.rear, st.front - st.length[:, None] * st.heading)
        assert s.time == pytest.approx(2.0)


def test_deterministic_and_traci_equals_libsumo():
    with SumoSession(DEFAULT_NET, config=SumoConfig(seed=3)) as s:
        a = _drive(s, 50)
    with SumoSession(DEFAULT_NET, config=SumoConfig(seed=3)) as s:
        b = _drive(s, 50)
    with SumoSession(DEFAULT_NET, config=SumoConfig(seed=3), backend="traci") as s:
        c = _drive(s, 50)
    assert np.array_equal(a.front, b.front) and np.allclose(a.front, c.front)


def _read_with_the_class_methods(session, ids) -> VehicleStates:
    """`read_state` as it was, through the `libsumo.vehicle` / TraCI methods one vehicle at a time."""
    veh = session.sim.vehicle
    from cosim.sim.sumo import heading_from_angle

    return VehicleStates(
        tuple(ids), np.array([veh.getPosition(v) for v in ids]),
        heading_from_angle(np.array([veh.getAngle(v) for v in ids])),
        np.array([veh.getSpeed(v) for v in ids]), np.array([veh.getAcceleration(v) for v in ids]),
        np.array([veh.getLength(v) for v in ids]), np.array([veh.getWidth(v) for v in ids]),
        tuple(veh.getLaneID(v) for v in ids))


@pytest.mark.parametrize("backend", ["libsumo", "traci"])
def test_the_bound_calls_read_and_move_as_the_vehicle_methods_do(backend):
    """`SumoSession.calls` (libsumo's compiled functions where it runs libsumo) reads the same states as
    the `vehicle` methods, sizes passed in by the caller included, and moves a vehicle as `moveToXY`."""
    with SumoSession(DEFAULT_NET, config=SumoConfig(seed=3), backend=backend) as s:
        install_routes_and_types(s)
        veh = s.sim.vehicle
        for i, lane in enumerate("012"):
            veh.add(f"v{i}", "main", typeID="car", depart="now", departLane=lane, departSpeed="15")
        veh.setLength("v1", 7.25)
        veh.setWidth("v1", 2.125)
        for _ in range(30):
            s.step()
        if backend == "libsumo":
            assert type(s.calls.position).__name__ == "builtin_function_or_method"
        ids = ("v2", "v0", "v1")
        want = _read_with_the_class_methods(s, ids)
        for got in (s.read_state(ids), s.read_state(ids, {"v1": (7.25, 2.125)})):
            assert got.ids == want.ids and got.lane_id == want.lane_id
            for f in ("front", "heading", "speed", "accel", "length", "width"):
                assert np.array_equal(getattr(got, f), getattr(want, f)), f
        x, y = (float(c) for c in want.front[0])
        s.calls.move_to_xy("v2", "", -1, x + 5.0, y, 90.0, 2)
        s.calls.set_previous_speed("v2", 12.5)
        s.step()
        assert np.allclose(s.read_state(("v2",)).front[0], [x + 5.0, y], atol=1e-6)
    assert s._calls is None  # bound to the session that ran; a restart binds afresh


def test_a_second_session_falls_back_to_traci_with_identical_results():
    """libsumo runs one simulation per process: the second session runs over TraCI, bit for bit the
    same (issue 7: SyncVectorEnv, check_env and SB3's DummyVecEnv need two in one process)."""
    with SumoSession(DEFAULT_NET, config=SumoConfig(seed=3)) as first:
        with SumoSession(DEFAULT_NET, config=SumoConfig(seed=3)) as second:
            assert first.backend == "libsumo" and second.backend == "traci" and second.fell_back
            with SumoSession(DEFAULT_NET, config=SumoConfig(seed=3)) as third:  # own label, own port
                assert third.backend == "traci" and third.sim is not second.sim
                c = _drive(third, 50)
            b = _drive(second, 50)
        a = _drive(first, 50)
    assert np.array_equal(a.front, b.front) and np.array_equal(a.front, c.front)
    assert np.array_equal(a.speed, b.speed) and np.array_equal(a.heading, b.heading)
    with SumoSession(DEFAULT_NET) as s:  # after close, libsumo is free again
        assert s.backend == "libsumo"
    assert second.backend == "libsumo"  # a closed fallback session would take libsumo next time


def test_clear_errors_for_missing_or_broken_nets(tmp_path):
    with pytest.raises(SumoError, match="no such file"):
        SumoSession(tmp_path / "nope.net.xml").start()
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id='x'")
    with pytest.raises(SumoError, match="not a valid SUMO network"):
        SumoSession(bad).start()
    with pytest.raises(SumoError, match="not running"):
        SumoSession(DEFAULT_NET).step()


def test_sumo_angle_convention():
    from cosim.sim.sumo import heading_from_angle, sumo_angle

    assert sumo_angle(np.array([1.0, 0.0])) == 90.0 and sumo_angle(np.array([0.0, 1.0])) == 0.0
    assert abs(sumo_angle(np.array([0.0, -1.0])) - 180.0) < 1e-9
    h = np.array([[0.8, 0.6], [-0.6, 0.8]])
    assert np.allclose(heading_from_angle(sumo_angle(h)), h)


def test_sumo_overrides_from_the_episode_key():
    from cosim.sim.sumo import parse_sumo_overrides

    cfg = parse_sumo_overrides("sublane_resolution=0.8, car_follow_model=IDM", SumoConfig(seed=5))
    assert cfg.sublane_resolution == 0.8 and cfg.car_follow_model == "IDM" and cfg.seed == 5
    assert parse_sumo_overrides("lanechange_duration=none", SumoConfig()).lanechange_duration is None
    with pytest.raises(InputError, match="seed"):
        parse_sumo_overrides("seed=3", SumoConfig())
    with pytest.raises(InputError, match="name=value"):
        parse_sumo_overrides("bogus", SumoConfig())
    for bad in ("sublane_resolution=nan", "sublane_resolution=-1", "lanechange_duration=abc"):
        with pytest.raises(InputError, match="--sumo"):
            parse_sumo_overrides(bad, SumoConfig())
