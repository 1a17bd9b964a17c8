"""gymnasium contract of cosim/I80-v0."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cosim.runtime.env  # (registers cosim/I80-v0)
import cosim.runtime.env_topdown


def _env(slot_dir, **kw):
    return gym.make("cosim/I80-v0", data_dir=str(slot_dir), **{"max_steps": 60, **kw})


def test_env_passes_the_full_checker_with_render(slot_dir):
    """check_env makes a second env to check rendering: two simulations in one process (TraCI for the
    second, cosim.sim.sumo)."""
    env = _env(slot_dir, render_mode="rgb_array")
    check_env(env.unwrapped)
    env.close()


def test_sync_vector_env_of_two_in_one_process(slot_dir):
    envs = gym.vector.SyncVectorEnv([lambda: _env(slot_dir, max_steps=10) for _ in range(2)])
    obs, _ = envs.reset(seed=[1, 2])
    assert obs["rasters"].shape == (2, 20, 4, 117, 24)
    for _ in range(12):  # past the end of the first episodes: autoreset
        obs, rewards, term, trunc, _ = envs.step(np.zeros((2, 2), dtype=np.float32))
    assert rewards.shape == (2,) and np.isfinite(rewards).all()
    envs.close()


def test_observations_are_the_agents_to_keep(slot_dir):
    """The loop's observation is a view of its ring buffer; the env hands out copies."""
    env = _env(slot_dir)
    obs, _ = env.reset(seed=1)
    kept = obs["states"].copy()
    env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert np.array_equal(obs["states"], kept)
    env.close()


def test_after_an_error_the_env_requires_reset(slot_dir):
    """Issue 11 item 6: a NaN action ends the episode; stepping on says to reset, reset recovers."""
    env = _env(slot_dir)
    env.reset(seed=1)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, np.nan], dtype=np.float32))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0, 0.0], dtype=np.float32))
    obs, _ = env.reset(seed=1)
    _, _, term, trunc, _ = env.step(np.array([0.0, 0.0], dtype=np.float32))
    assert obs["states"].shape == (20, 5)
    env.close()


def test_stepping_after_the_end_says_reset(slot_dir):
    env = _env(slot_dir, max_steps=2)
    env.reset(seed=1)
    for _ in range(2):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
    assert (term or trunc) and info["result"]["outcome"] is not None
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0, 0.0], dtype=np.float32))
    env.close()


def test_bad_traffic_is_refused_when_the_env_is_made(slot_dir):
    from cosim.errors import InputError

    with pytest.raises(InputError, match="unknown traffic"):
        _env(slot_dir, traffic="foo")


def test_stable_baselines3_ppo_trains_a_few_hundred_steps(slot_dir):
    """SB3's DummyVecEnv holds its envs in one process (TraCI fallback). Optional: pip install '.[rl]'."""
    sb3 = pytest.importorskip("stable_baselines3")
    env = gym.make("cosim/I80-v0", data_dir=str(slot_dir), max_steps=40)
    model = sb3.PPO("MultiInputPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, verbose=0,
                    device="cpu", policy_kwargs={"net_arch": [16]})
    model.learn(total_timesteps=192)
    assert model.num_timesteps >= 192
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


@pytest.mark.parametrize("context", [None, "spawn", "forkserver"])
def test_async_vector_env_recipe_with_every_start_method(slot_dir, context):
    """The README recipe as written (default context: fork on Linux) and the other start methods (issue
    11 item 1: with fork it hung in reset, torch's OpenMP pool does not survive fork)."""
    kw = {} if context is None else {"context": context}
    envs = gym.vector.AsyncVectorEnv(
        [lambda: gym.make("cosim.runtime.env:cosim/I80-v0", data_dir=str(slot_dir), max_steps=30)
         for _ in range(2)],
        **kw,
    )
    obs, _ = envs.reset(seed=[1, 2])
    assert obs["rasters"].shape == (2, 20, 4, 117, 24)
    for _ in range(3):
        obs, rewards, term, trunc, _ = envs.step(np.zeros((2, 2), dtype=np.float32))
    assert rewards.shape == (2,)
    envs.close()


def test_rgb_render(slot_dir):
    """A top-down view by default (the raster view: tests/cosim/learn/test_env_rl.py)."""
    env = _env(slot_dir, render_mode="rgb_array")
    env.reset(seed=2)
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == (224, 512, 3)
    assert (img == np.array(cosim.runtime.env_topdown.TOPDOWN_COLOURS["ego"], np.uint8)).all(axis=-1).any()
    env.close()


def _vehicle(env) -> tuple[int, int]:
    """(id, last logged frame) of one of the slot's episode vehicles."""
    u = env.unwrapped
    vid = int(u._vehicles[0])
    return vid, int(u.world.log(u.slot).track(vid).frames[-1])


def test_after_a_failed_reset_step_says_call_reset_first(slot_dir):
    """Issue 16 item 7: a reset that fails (a start frame without context) leaves no half-made episode;
    step() then says to reset (it raised an internal 'outcome must be one of ..., got None')."""
    env = _env(slot_dir)
    vid, last = _vehicle(env)
    env.reset(seed=1)  # (gymnasium's own checker wrapper cannot step after a failed *first* reset)
    with pytest.raises(ValueError, match="leaves no context"):
        env.reset(seed=1, options={"vehicle_id": vid, "start_frame": last})
    with pytest.raises(RuntimeError, match=r"reset\(\) failed.*call reset\(\) first"):
        env.step(np.array([0.0, 0.0], dtype=np.float32))
    obs, info = env.reset(seed=1, options={"vehicle_id": vid})  # and a good reset recovers
    assert info["vehicle_id"] == vid and obs["states"].shape == (20, 5)
    env.step(np.array([0.0, 0.0], dtype=np.float32))
    env.close()


@pytest.mark.parametrize("options, match", [
    ({"vehicle": 31}, "unknown key.*'vehicle'.*known: vehicle_id, start_frame"),
    ({"vehicle_id": "@VID+0.7"}, "vehicle_id must be an integer"),
    ({"vehicle_id": "@VID", "start_frame": 12.5}, "start_frame must be an integer"),
    ({"vehicle_id": True}, "vehicle_id must be an integer"),
])
def test_reset_options_are_checked(slot_dir, options, match):
    """Issue 16 item 7: unknown option keys were ignored and vehicle_id=31.7 became 31."""
    env = _env(slot_dir)
    vid, _ = _vehicle(env)
    env.reset(seed=1)
    options = {k: (vid + 0.7 if v == "@VID+0.7" else vid if v == "@VID" else v) for k, v in options.items()}
    with pytest.raises(ValueError, match=match):
        env.reset(seed=1, options=options)
    with pytest.raises(RuntimeError, match=r"call reset\(\) first"):
        env.step(np.array([0.0, 0.0], dtype=np.float32))
    _, info = env.reset(seed=1, options={"vehicle_id": float(vid)})  # an integral float is an integer
    assert info["vehicle_id"] == vid
    env.close()
