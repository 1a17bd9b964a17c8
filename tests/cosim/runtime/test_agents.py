"""Controlled agents: the ego and controller-driven traffic on one loop (issue 7)."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest

from cosim.runtime.controller_factory import build_controller
from cosim.runtime.episode import Episode, EpisodeConfig
from cosim.runtime.results import EpisodeKey
from cosim.sim.sumo import SumoSession
from cosim.sim.traffic.controlled import AgentGroup
from cosim.sim.traffic.log import AgentLog
from ppuu.control.baselines import IdmController
from ppuu.observation import CONTEXT

SLOT = "0500-0515"


def _key(world, vid, controller="idm", traffic="idm", seed=0):
    start = int(world.log(SLOT).track(vid).frames[0])
    return EpisodeKey(SLOT, int(vid), controller, traffic, seed, start, **world.identity(SLOT))


class _Spy(IdmController):
    """IDM that records which agents it drove and what it was told about them."""

    def __init__(self):
        super().__init__()
        self.acted: dict[str, int] = {}
        self.reset_ids: list[str] = []
        self.batch_sizes: list[int] = []

    def reset(self, ids=()):
        self.reset_ids += list(ids)

    def act(self, obs):
        assert obs.rasters.shape == (len(obs), CONTEXT, 4, 117, 24)
        assert len(obs.ids) == len(obs) == len(set(obs.ids))
        assert obs.neighbours.centre.shape[0] == len(obs)
        # Each agent's own footprint is in its channel 3 (a motorcycle narrower than a pixel covers
        # none fully).
        assert (obs.rasters[:, -1, 3].max(axis=(1, 2)) > 100).all()
        for i in obs.ids:
            self.acted[i] = self.acted.get(i, 0) + 1
        self.batch_sizes.append(len(obs))
        return super().act(obs)


def test_idm_traffic_every_vehicle_is_driven_after_its_context(world):
    vid = world.pick_vehicles(SLOT, 3)[1]
    spy = _Spy()
    key = _key(world, vid)
    ep = Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=80),
                 traffic_controllers={"idm": spy})
    r = ep.run()
    assert r.outcome in ("timeout", "success"), asdict(r)
    (group,) = ep._groups
    n = int(r.vehicles.split("=")[1])
    assert r.vehicles == f"idm={n}" and n == group.entered > 50
    # One act per step for the whole group (not one per vehicle), with many agents at once.
    assert max(spy.batch_sizes) > 30 and len(spy.batch_sizes) <= r.steps + CONTEXT
    # Every vehicle that was handed over was announced once, before it acted.
    assert group.handed_over == len(spy.acted) == len(set(spy.reset_ids))
    assert set(spy.reset_ids) == set(spy.acted)
    # Nothing replayed: no vehicle of the log is placed by a replay or SUMO provider.
    assert ep._providers == []
    # The record's traffic vehicle time is the agents the controller drove, step by step.
    assert r.traffic_agent_steps == sum(spy.batch_sizes) > 0
    assert r.traffic_vehicle_minutes == pytest.approx(sum(spy.batch_sizes) * 0.1 / 60)


def test_mixed_traffic_counts_each_provider(world):
    vid = world.pick_vehicles(SLOT, 3)[1]
    key = _key(world, vid, traffic="replay:0.5,idm:0.5")
    r = Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=40)).run()
    assert r.outcome in ("timeout", "success"), asdict(r)
    counts = dict(item.split("=") for item in r.vehicles.split(","))
    assert set(counts) == {"idm", "replay"}
    assert all(int(c) > 20 for c in counts.values())


def test_traffic_crashes_are_counted_and_do_not_end_the_episode(world):
    """Constant-speed traffic in a jam rear-ends the cars ahead: both leave, the ego goes on."""
    vid = world.pick_vehicles(SLOT, 3)[1]
    key = _key(world, vid, controller="idm", traffic="keep-lane")
    ep = Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=150))
    r = ep.run()
    assert r.traffic_collisions > 0, asdict(r)
    assert r.outcome != "error", r.error
    kinds = [e[1] for e in ep.traffic_events]
    assert kinds.count("collision") == r.traffic_collisions and kinds.count("off_road") == r.traffic_off_road
    # An episode that ended on time was not ended by the traffic crashes.
    assert r.steps == 150 or r.outcome in ("collision", "off_road", "success")


def test_same_key_same_record_with_controlled_traffic(world):
    vid = world.pick_vehicles(SLOT, 2)[0]
    key = _key(world, vid, traffic="replay:0.5,idm:0.5", seed=2)
    runs = [asdict(Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=40)).run())
            for _ in range(2)]
    for r in runs:
        for k in ("ms_per_step", "ms_controller", "code_version"):
            r.pop(k)
    assert runs[0] == runs[1]


def test_expert_traffic_reproduces_replay(world):
    """Traffic driven by the log's own actions through the kinematic model stays on its log: the ego's
    expert run in it succeeds as in replay."""
    vid = world.pick_vehicles(SLOT, 3)[1]
    key = _key(world, vid, controller="expert", traffic="expert")
    r = Episode(world, key, build_controller(key, world), EpisodeConfig()).run()
    assert r.outcome == "success" and r.traffic_collisions == 0, asdict(r)


# -- AgentGroup in isolation ----------------------------------------------------------------------


def _straight_log(vid, n=60, v=20.0, y=-5.55):
    x = 10.0 + v * 0.1 * np.arange(n)
    states = np.column_stack([x, np.full(n, y), np.ones(n), np.zeros(n), np.full(n, v)])[:-1]
    return AgentLog(vid, 1, states, np.zeros((len(states) - 1, 2)))


def test_ring_buffer_gives_the_last_context_frames_oldest_first(world):
    with SumoSession(world.net_file) as session:
        from cosim.sim.traffic.base import install_routes_and_types

        install_routes_and_types(session)
        g = AgentGroup("t", session)
        g.add("a", _straight_log(1), 1, 4.5, 1.8)
        for step in range(CONTEXT + 7):
            frame = 1 + step
            if g.k:
                g.set_actions(np.zeros((g.k, 2)))
            g.advance(frame)
            marks = np.full((g.n, 4, 117, 24), step % 256, dtype=np.uint8)
            g.append(step, marks)
            if step == CONTEXT - 2:
                assert g.k == 0  # 19 frames: not acting yet
        rasters, states = g.context(step)
        assert rasters.shape == (1, CONTEXT, 4, 117, 24)
        assert rasters[0, :, 0, 0, 0].tolist() == list(range(step - CONTEXT + 1, step + 1))
        assert np.all(np.diff(states[0, :, 0]) > 0)  # x grows: oldest first
        assert np.shares_memory(rasters, g.rasters)  # a view, not a copy


def test_removal_keeps_acting_rows_first(world):
    with SumoSession(world.net_file) as session:
        g = AgentGroup("t", session)
        for i in range(5):
            g.add(str(i), _straight_log(i), 1, 4.5, 1.8)
        g.age[:3] = CONTEXT  # rows 0-2 acting
        g.k = 3
        g.state[:5, 0] = np.arange(5)
        g.remove([1, 3])
        assert g.n == 3 and g.k == 2
        assert g.ids[:2] == ["0", "2"] and g.ids[2] == "4"
        assert g.state[:3, 0].tolist() == [0.0, 2.0, 4.0]


def test_a_held_brake_stops_the_car_and_never_reverses(world):
    """SUMO's vehicles never reverse; neither do ours (the decision of issue 11)."""
    with SumoSession(world.net_file) as session:
        g = AgentGroup("t", session)
        g.add("a", _straight_log(1, v=3.0), 1, 4.5, 1.8)
        g.age[0], g.k = CONTEXT, 1
        xs = []
        for frame in range(2, 22):
            g.set_actions(np.array([[-9.0, 0.0]]))
            g.advance(frame)
            xs.append(g.state[0, 0])
        assert g.state[0, 4] == 0.0
        assert np.all(np.diff(xs) >= 0) and xs[-1] == xs[-2]


@pytest.mark.parametrize("traffic", ["idm", "replay:0.5,idm:0.5"])
def test_gym_env_with_controlled_traffic(slot_dir, traffic):
    import gymnasium as gym

    env = gym.make("cosim.runtime.env:cosim/I80-v0", data_dir=str(slot_dir), max_steps=20, traffic=traffic)
    obs, _ = env.reset(seed=3)
    assert obs["rasters"].shape == (20, 4, 117, 24)
    done = False
    for _ in range(20):
        obs, reward, term, trunc, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
        done = term or trunc
        if done:
            break
    assert done and "idm=" in info["result"]["vehicles"]
    env.close()


class _NanForOne(IdmController):
    """IDM that returns a NaN action for one traffic car (the first it drives for a while), every step."""

    def __init__(self):
        super().__init__()
        self.victim: str | None = None
        self.seen_after: list[str] = []
        self.calls = 0

    def act(self, obs):
        a = super().act(obs)
        self.calls += 1
        if self.victim is None and self.calls >= 3:
            self.victim = obs.ids[len(obs) // 2]
        if self.victim in obs.ids:
            if self.calls > 3:
                self.seen_after.append(self.victim)
            a[obs.ids.index(self.victim)] = np.nan
        return a


def test_a_nan_action_of_one_traffic_car_removes_that_car_only(world):
    """Issue 16 item 10: one traffic car's NaN action ended the whole episode with an error record that
    did not name the car; now that car is removed as a crashed agent (counted, named) and the episode
    goes on."""
    vid = world.pick_vehicles(SLOT, 3)[1]
    bad = _NanForOne()
    key = _key(world, vid)
    ep = Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=60),
                 traffic_controllers={"idm": bad})
    r = ep.run()
    assert r.outcome != "error", r.error
    assert bad.victim is not None and bad.seen_after == []  # removed at once, never asked again
    events = [e for e in ep.traffic_events if e[1] == "bad_action"]
    assert [e[2] for e in events] == [bad.victim]
    assert r.traffic_collisions >= 1
    assert r.steps == 60 or r.outcome in ("success", "collision", "off_road")
    assert bad.victim not in ep._groups[0].ids
