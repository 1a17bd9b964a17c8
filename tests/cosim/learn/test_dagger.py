"""DAgger rounds (cosim.learn.dagger, ppuu.train.dagger): what the recorder keeps is what the ego's controller
saw, the teacher labels every step, a killed round resumes, and the rounds become cloning batches."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cosim.errors import InputError
from cosim.learn.dagger import DaggerConfig, DaggerRecorder, collect_round, teacher_drives
from cosim.learn.egos import TestEgo

SLOT = "0500-0515"
STEPS = 12


class SpyTeacher:
    """A cheap teacher: brakes gently, steers a little, and keeps a copy of every observation's window."""

    name = "spy"

    def __init__(self):
        self.windows, self.states = [], []

    def reset(self, ids=()):
        pass

    def act(self, obs):
        self.windows.append(obs.rasters[0].copy())
        self.states.append(obs.states[0].copy())
        return np.tile(np.array([[-0.3, 0.001]], dtype=np.float32), (len(obs), 1))


class Student:
    name = "student"

    def reset(self, ids=()):
        pass

    def act(self, obs):
        return np.tile(np.array([[0.2, 0.0]], dtype=np.float32), (len(obs), 1))


def _ego(world):
    vid = world.pick_vehicles(SLOT, 1)[0]
    return TestEgo(SLOT, int(vid), int(world.log(SLOT).track(vid).frames[0]))


def test_the_recorder_keeps_what_the_ego_saw_and_the_teachers_labels(world, slot_dir):
    from cosim.api import run_episode  # `import cosim` is tests/cosim under pytest

    ego = _ego(world)
    for drives in (True, False):
        spy = SpyTeacher()
        rec = DaggerRecorder(spy, Student(), teacher_drives=drives)
        r = run_episode(rec, slot=SLOT, vehicle_id=ego.vehicle_id, max_steps=STEPS, data=slot_dir)
        assert r.outcome == "timeout" and r.steps == STEPS
        a = rec.arrays()
        w = int(a["window"])
        assert len(a["labels"]) == STEPS and len(a["frames"]) == w - 1 + STEPS == len(a["states"])
        for s in range(STEPS):  # step s's window is frames[s : s + w]: exactly what the controller saw
            assert np.array_equal(a["frames"][s:s + w], spy.windows[s])
            assert np.allclose(a["states"][s:s + w], spy.states[s])
        assert np.allclose(a["labels"], [-0.3, 0.001])
        assert np.allclose(a["executed"], [-0.3, 0.001] if drives else [0.2, 0.0])


def test_a_round_resumes_and_becomes_cloning_batches(world, slot_dir, tmp_path):
    from ppuu.train.common import FlagError
    from ppuu.train.dagger import DaggerSource

    ego = _ego(world)
    cfg = DaggerConfig(round=0, episodes=2, max_steps=STEPS)
    teachers = []

    def factory(_):
        teachers.append(SpyTeacher())
        return teachers[-1]

    collect_round(cfg, tmp_path, progress=False, egos=[ego, ego], data=slot_dir, teacher_factory=factory)
    root = tmp_path / "round-0"
    assert sorted(p.name for p in root.glob("episode-*.npz")) == ["episode-000.npz", "episode-001.npz"]
    (root / "episode-001.npz").unlink()  # as if killed during the second episode
    recs = collect_round(cfg, tmp_path, progress=False, egos=[ego, ego], data=slot_dir,
                         teacher_factory=factory)
    assert len(teachers) == 3 and [r.steps for r in recs] == [STEPS, STEPS]
    lines = [json.loads(x) for x in (root / "records.jsonl").read_text().splitlines()]
    assert [x["dagger_episode"] for x in lines] == [0, 1, 1] and all(x["teacher_drives"] for x in lines)
    with pytest.raises(InputError, match="other settings"):
        collect_round(DaggerConfig(round=0, episodes=2, max_steps=STEPS + 1), tmp_path, progress=False,
                      egos=[ego], data=slot_dir, teacher_factory=factory)

    class Val:
        normaliser = None
        description = {"source": "val"}

    src = DaggerSource(tmp_path, Val(), seed=3)
    assert len(src) == 2 * STEPS and src.description["rounds"] == ["round-0"]
    b = src.batch(np.array([0, STEPS + 5]), 20)
    spy = teachers[0]
    assert torch.equal(b.context_images[0], torch.from_numpy(spy.windows[0][:, :3]).float() / 255)
    assert torch.equal(b.ego_images[0], torch.from_numpy(spy.windows[0][-1, 3:4]).float() / 255)
    assert torch.allclose(b.actions[:, 0], torch.tensor([[-0.3, 0.001]] * 2))
    assert b.context_states.shape == (2, 20, 5) and b.target_images.shape[1] == 0
    first = [next(src.train_batches(k, 4, 20, 1)).context_states for k in (0, 7)]
    again = src.train_batches(0, 4, 20, 1)
    assert torch.equal(next(again).context_states, first[0])  # batch k is a function of (seed, k)
    with pytest.raises(ValueError, match="20 frames"):
        src.batch(np.array([0]), 10)
    with pytest.raises(FlagError, match="no round"):
        DaggerSource(tmp_path / "nothing", Val())


def test_the_drivers_coin_is_seeded_and_bad_settings_are_one_line():
    cfg = DaggerConfig(round=2, beta=0.5, student="cfm-km-pl-cpu-s1", episodes=200)
    drives = [teacher_drives(cfg, k) for k in range(200)]
    assert drives == [teacher_drives(cfg, k) for k in range(200)] and 60 < sum(drives) < 140
    assert not any(teacher_drives(DaggerConfig(beta=0.0, student="x"), k) for k in range(20))
    with pytest.raises(InputError, match="student"):
        DaggerConfig(beta=0.5)
    with pytest.raises(InputError, match="beta"):
        DaggerConfig(beta=1.5)
