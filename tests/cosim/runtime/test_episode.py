"""The co-simulation loop: replay fidelity, the expert gate, outcomes, determinism, SUMO reactions."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest

from cosim.runtime.controller_factory import build_controller
from cosim.runtime.episode import SUCCESS_X, Episode, EpisodeConfig
from cosim.runtime.results import EpisodeKey
from cosim.sim.sumo import SumoSession
from cosim.sim.traffic.replay import ReplayProvider

RUNTIME_SLOT = "0500-0515"  # the slot of the `slot_dir` fixture (tests/conftest.py)

TIMING_FIELDS = {"ms_per_step", "ms_controller", "code_version"}


def _key(world, vid, controller="expert", traffic="replay", seed=0, predictor=""):
    start = int(world.log(RUNTIME_SLOT).track(vid).frames[0])
    return EpisodeKey(RUNTIME_SLOT, int(vid), controller, traffic, seed, start, predictor=predictor)


def _run(world, key, config=None):
    return Episode(world, key, build_controller(key, world), config or EpisodeConfig()).run()


def test_replayed_vehicles_are_where_the_log_has_them(world):
    log = world.log(RUNTIME_SLOT)
    ids = sorted(log.tracks)
    f0 = log.first_frame + 200
    worst = 0.0
    with SumoSession(world.net_file) as session:
        provider = ReplayProvider(session, log, ids)
        for f in range(f0 - 5, f0 + 100):
            provider.place(f)
            session.step()
            if f < f0:
                continue
            want = log.at(f)
            got = session.read_state([str(v) for v in want.vehicle_id])
            assert got.ids == tuple(str(v) for v in want.vehicle_id)
            worst = max(worst, float(np.abs(got.front - want.front).max()))
            heading_err = np.abs(got.heading - want.heading).max()
            assert heading_err < 1e-3
    assert len(want.vehicle_id) > 50
    assert worst < 0.01, f"replay position error {worst:.4f} m"


def test_expert_reproduces_the_log_in_replay(world):
    """The fidelity gate: the log's own actions reach the end with no collision."""
    vehicles = world.pick_vehicles(RUNTIME_SLOT, 3)
    for vid in vehicles:
        r = _run(world, _key(world, vid))
        assert r.outcome == "success", asdict(r)
        assert r.collision == "" and r.sumo_collisions == 0
        assert r.final_x >= SUCCESS_X
        # The ego followed its own log: its final position matches the log at that frame.
        track = world.log(RUNTIME_SLOT).track(vid)
        k = int(np.searchsorted(track.front[:, 0], SUCCESS_X))
        assert abs(r.final_x - track.front[k, 0]) < 0.05 + track.speed[k] * 0.1


def test_same_key_gives_an_identical_record(world):
    vid = world.pick_vehicles(RUNTIME_SLOT, 2)[1]
    a = asdict(_run(world, _key(world, vid, "idm", "sumo", seed=3)))
    b = asdict(_run(world, _key(world, vid, "idm", "sumo", seed=3)))
    for k in TIMING_FIELDS:
        a.pop(k), b.pop(k)
    assert a == b


def test_keep_lane_crashes_into_a_jam_and_is_classified(world):
    """Constant speed in congested replay traffic: the ego runs into the car ahead."""
    results = [_run(world, _key(world, vid, "keep-lane")) for vid in world.pick_vehicles(RUNTIME_SLOT, 4)]
    crashes = [r for r in results if r.outcome == "collision"]
    assert crashes, [r.outcome for r in results]
    assert all(r.collision in ("ahead", "behind", "side") and r.collision_with for r in crashes)
    assert any(r.collision == "ahead" for r in crashes)


class _Brake:
    """Stops the ego and holds it: SUMO traffic behind must see it and stop too."""

    name = "brake"

    def reset(self, n):
        pass

    def act(self, obs):
        v = obs.state[:, 4]
        return np.stack([np.where(v > 0.5, -4.0, -v / 0.1), np.zeros_like(v)], 1)


def test_sumo_traffic_reacts_to_a_stopped_ego(world):
    vid = world.pick_vehicles(RUNTIME_SLOT, 3)[1]
    key = _key(world, vid, "brake", "sumo")
    r = Episode(world, key, _Brake(), EpisodeConfig(max_steps=200)).run()
    # In replay a stopped ego is rear-ended; SUMO drivers stop behind it instead.
    assert r.outcome == "timeout", asdict(r)
    replay = Episode(world, _key(world, vid, "brake", "replay"), _Brake(), EpisodeConfig(max_steps=200)).run()
    assert replay.outcome == "collision" and replay.collision == "behind"


def test_a_nan_action_is_an_error_record_not_a_crash(world):
    class Bad:
        name = "bad"

        def reset(self, n):
            pass

        def act(self, obs):
            return np.full((1, 2), np.nan)

    vid = world.pick_vehicles(RUNTIME_SLOT, 1)[0]
    r = Episode(world, _key(world, vid, "bad"), Bad()).run()
    assert r.outcome == "error" and "bad action" in r.error


def test_oracle_needs_replay_traffic(world):
    vid = world.pick_vehicles(RUNTIME_SLOT, 1)[0]
    r = _run(world, _key(world, vid, "dfm-km-mpc", "sumo", predictor="oracle"))
    assert r.outcome == "error" and "replay" in r.error


@pytest.mark.parametrize("predictor", ["constant-velocity", "oracle"])
def test_dfm_km_mpc_drives_an_episode(world, predictor):
    vid = world.pick_vehicles(RUNTIME_SLOT, 3)[1]
    r = _run(world, _key(world, vid, "dfm-km-mpc", predictor=predictor), EpisodeConfig(max_steps=120))
    assert r.outcome in ("success", "timeout"), asdict(r)
    assert r.distance_m > 30 and r.predictor == predictor


def test_sumo_overrides_run_and_are_recorded(world):
    from dataclasses import replace

    vid = world.pick_vehicles(RUNTIME_SLOT, 2)[1]
    key = replace(_key(world, vid, "idm", "sumo"), sumo="sublane_resolution=0.8,car_follow_model=IDM")
    r = Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=40)).run()
    assert r.outcome in ("timeout", "success"), asdict(r)
    assert r.sumo == key.sumo and r.key_id() == key.id()
