"""gymnasium contract of cosim/I80-v0."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import cosim.env  # noqa: F401  (registers cosim/I80-v0)


def _env(slot_dir, **kw):
    return gym.make("cosim/I80-v0", data_dir=str(slot_dir), max_steps=60, **kw)


def test_env_passes_the_checker(slot_dir):
    env = _env(slot_dir)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_observation_and_episode_end(slot_dir):
    env = _env(slot_dir)
    obs, info = env.reset(seed=1)
    assert obs["rasters"].shape == (20, 4, 117, 24) and obs["rasters"].dtype == np.uint8
    assert obs["states"].shape == (20, 5) and obs["states"].dtype == np.float32
    assert obs["rasters"][:, 3].max() == 255  # the ego footprint
    total = 0.0
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
        assert reward <= 0.0
        total += reward
        if terminated or truncated:
            break
    assert terminated or truncated
    assert info["result"]["outcome"] in ("collision", "off_road", "success", "timeout", "log_exhausted")
    env.close()


def test_same_seed_same_trajectory(slot_dir):
    def rollout(seed):
        env = _env(slot_dir)
        obs, _ = env.reset(seed=seed)
        out = [obs["states"][-1].copy()]
        for _ in range(15):
            obs, *_ = env.step(np.array([0.5, 0.02], dtype=np.float32))
            out.append(obs["states"][-1].copy())
        env.close()
        return np.stack(out)

    assert np.array_equal(rollout(4), rollout(4))


def test_async_vector_env_runs_one_libsumo_per_process(slot_dir):
    envs = gym.vector.AsyncVectorEnv(
        [lambda: gym.make("cosim.env:cosim/I80-v0", data_dir=str(slot_dir), max_steps=30) for _ in range(2)],
        context="spawn",
    )
    obs, _ = envs.reset(seed=[1, 2])
    assert obs["rasters"].shape == (2, 20, 4, 117, 24)
    for _ in range(5):
        obs, rewards, term, trunc, _ = envs.step(np.zeros((2, 2), dtype=np.float32))
    assert rewards.shape == (2,)
    envs.close()


def test_rgb_render(slot_dir):
    env = _env(slot_dir, render_mode="rgb_array")
    env.reset(seed=2)
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == (117 * 3, 24 * 3, 3)
    assert (img == 255).all(axis=-1).any()  # the ego footprint in white
    env.close()
