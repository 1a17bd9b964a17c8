"""cosim/I80-v0 as an env RL libraries learn from (issue 20 item 6): the config dict, the image and vector
observations, normalised actions, the top-down render, `cosim.learn.rl`'s extractor and SB3's checker.  The
SB3 tests skip where stable-baselines3 is absent (CI installs no `rl` extra)."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

import cosim.runtime.env  # noqa: F401  (registers cosim/I80-v0)
from cosim.errors import InputError
from cosim.runtime.env_config import DEFAULT_CONFIG, env_config
from cosim.runtime.env_observations import image_observation, vector_features, vector_observation
from cosim.runtime.env_topdown import TOPDOWN_COLOURS, TOPDOWN_SIZE
from ppuu.kinematics import ACTION_HIGH, ACTION_LOW
from ppuu.observation import Neighbours, Observation

RL_CONFIGS = {
    "image": {"observation": {"type": "image"}},
    "vector": {"observation": {"type": "vector"}},
    "image+vector": {"observation": {"type": "image+vector", "frames": 2, "stride": 5}},
}


def _env(slot_dir, config=None, **kw):
    return gym.make("cosim/I80-v0", data_dir=str(slot_dir), config={"max_steps": 40, **(config or {})}, **kw)


# -- the config dict -------------------------------------------------------------------------------


@pytest.mark.parametrize("config, match", [
    ({"obsevation": {}}, r"^config: unknown key\(s\) 'obsevation'; known: slot, traffic, max_steps"),
    ({"reward": {"sped": 1.0}}, r"^config\['reward'\]: unknown key\(s\) 'sped'; known: proximity, lane"),
    ({"observation": {"type": "pixels"}}, r"^config\['observation'\]\['type'\]: one of rasters, image"),
    ({"observation": {"frames": 0}}, r"^config\['observation'\]\['frames'\]: a positive integer, got 0"),
    ({"observation": {"frames": 10}}, r"40 channels .* fewer than the width 36"),
    ({"observation": {"frames": 5, "stride": 5}}, r"span more than the 20 rasters"),
    ({"observation": {"width": 25}}, r"\['width'\]: 24 or more"),
    ({"observation": "image"}, r"^config\['observation'\]: a dict, got str"),
    ({"reward": {"speed": float("nan")}}, r"^config\['reward'\]\['speed'\]: a finite number"),
    ({"max_steps": 0}, r"^config\['max_steps'\]: a positive integer"),
    ({"normalise_actions": "yes"}, r"^config\['normalise_actions'\]: True or False"),
    ({"render": "3d"}, r"^config\['render'\]: one of topdown, raster"),
    ({"vehicles": []}, r"^config\['vehicles'\]: an empty list"),
    ({"vehicles": 31}, r"^config\['vehicles'\]: a list of vehicle ids"),
])
def test_bad_config_is_one_line_naming_the_key(config, match):
    with pytest.raises(InputError, match=match) as err:
        env_config(config)
    assert "\n" not in str(err.value)


def test_config_defaults_and_shorthands():
    cfg = env_config({"observation": {"type": "image"}, "reward": {"speed": 2}}, max_steps=80)
    assert cfg.observation.type == "image"
    assert cfg.observation.frames == DEFAULT_CONFIG["observation"]["frames"]
    assert cfg.reward.speed == 2 and cfg.reward.lane == 0.2 and cfg.max_steps == 80
    assert env_config().to_dict() == DEFAULT_CONFIG
    with pytest.raises(InputError, match="max_steps given twice"):
        env_config({"max_steps": 50}, max_steps=60)
    assert env_config({"max_steps": 50}, max_steps=50).max_steps == 50


def test_gym_make_takes_the_config_and_refuses_a_bad_key(slot_dir):
    with pytest.raises(InputError, match=r"config\['observation'\]: unknown key\(s\) 'frame'"):
        _env(slot_dir, {"observation": {"type": "image", "frame": 2}})
    env = _env(slot_dir, {"observation": {"type": "image", "frames": 3, "width": 24}})
    assert env.observation_space.shape == (12, 117, 24) and env.unwrapped.config["max_steps"] == 40
    assert gym.spec("cosim/I80-v0").max_episode_steps == 1500
    env.close()


def test_a_vehicle_outside_the_slot_is_refused(slot_dir):
    with pytest.raises(InputError, match=r"config\['vehicles'\]: 999999 is not a vehicle"):
        _env(slot_dir, {"vehicles": [999999]})


# -- observations ----------------------------------------------------------------------------------


def test_image_observation_stacks_the_last_frames_and_pads():
    rasters = np.zeros((20, 4, 117, 24), dtype=np.uint8)
    rasters[:, 0, 0, 0] = np.arange(20)  # frame index in one pixel
    img = image_observation(rasters, frames=3, stride=5, width=36)
    assert img.shape == (12, 117, 36) and img.dtype == np.uint8
    assert img[[0, 4, 8], 0, 6].tolist() == [9, 14, 19]  # oldest first, the newest last
    assert not img[..., :6].any() and not img[..., 30:].any()


def _observation(neighbours: list[tuple]) -> Observation:
    """The ego (4 m long, rear at x = 100, y = -10, heading +x, 10 m/s) and neighbours (dx, dy, speed) of
    its centre."""
    states = np.tile(np.array([100.0, -10.0, 1.0, 0.0, 10.0], dtype=np.float32), (1, 20, 1))
    m = len(neighbours)
    centre = np.array([[[102.0 + dx, -10.0 + dy] for dx, dy, _ in neighbours]]).reshape(1, m, 2)
    speed = np.array([[v for *_, v in neighbours]]).reshape(1, m)
    nb = Neighbours(centre, np.tile([1.0, 0.0], (1, m, 1)), speed, np.full((1, m), 5.0), np.full((1, m), 2.0),
                    np.ones((1, m), bool))
    return Observation(rasters=np.zeros((1, 20, 4, 117, 24), np.uint8), states=states,
                       length=np.array([4.0]), width=np.array([2.0]), lane_offset=np.array([0.5]),
                       lane_heading=np.array([[1.0, 0.0]]), neighbours=nb)


def test_vector_observation_in_the_ego_frame_nearest_first():
    obs = _observation([(30.0, 0.0, 5.0), (-8.0, 3.7, 12.0)])
    v = vector_observation(obs, (0.0, -20.0, 200.0, 0.0), neighbours=3)
    names = vector_features(3)
    assert v.shape == (len(names),) == (25,) and v.dtype == np.float32
    got = dict(zip(names, v.tolist(), strict=True))
    assert got["speed/30m/s"] == pytest.approx(1 / 3)
    assert got["lane_offset/1.85m"] == pytest.approx(0.5 / 1.85)
    assert got["accel/9m/s2"] == 0 and got["yaw_rate/1rad/s"] == 0 and got["road_y/half_width"] == 0
    assert got["road_x/length"] == pytest.approx(0.5)
    # Nearest first: the car 8 m behind in the left lane, then the one 30 m ahead; the third row is empty.
    assert [got[f"n0.{k}"] for k in ("present", "dx/50m", "dy/10m", "dvx/10m/s")] == pytest.approx(
        [1, -8 / 50, 0.37, 0.2])
    assert [got[f"n1.{k}"] for k in ("present", "dx/50m", "dy/10m", "dvx/10m/s")] == pytest.approx(
        [1, 30 / 50, 0.0, -0.5])
    assert not v[-6:].any()


@pytest.mark.parametrize("name", list(RL_CONFIGS))
def test_rl_observations_are_in_their_space_and_copies(slot_dir, name):
    env = _env(slot_dir, {**RL_CONFIGS[name], "normalise_actions": True})
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    kept = {k: v.copy() for k, v in obs.items()} if isinstance(obs, dict) else obs.copy()
    obs2, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert env.observation_space.contains(obs2)
    same = (all(np.array_equal(obs[k], kept[k]) for k in kept) if isinstance(obs, dict)
            else np.array_equal(obs, kept))
    assert same
    env.close()


# -- actions and reward ----------------------------------------------------------------------------


def test_normalised_actions_map_onto_the_bounds(slot_dir):
    env = _env(slot_dir, {"normalise_actions": True})
    u = env.unwrapped
    assert env.action_space.low.tolist() == [-1, -1] and env.action_space.high.tolist() == [1, 1]
    assert u.physical_action([-1, -1]).tolist() == list(ACTION_LOW)
    assert u.physical_action([1, 1]).tolist() == list(ACTION_HIGH)
    assert u.physical_action([0, 0]).tolist() == [(ACTION_LOW[0] + ACTION_HIGH[0]) / 2, 0.0]
    assert u.physical_action([3, -7]).tolist() == [ACTION_HIGH[0], ACTION_LOW[1]]  # clipped first
    raw = _env(slot_dir)  # the same episode driven with the physical actions
    actions = [np.array([0.6, 0.1]), np.array([-0.4, -0.2]), np.array([1.0, 0.0])]
    a, _ = env.reset(seed=3)
    b, _ = raw.reset(seed=3)
    for act in actions:
        a, *_ = env.step(act.astype(np.float32))
        b, *_ = raw.step(u.physical_action(act).astype(np.float32))
    assert np.allclose(a["states"], b["states"], atol=1e-5)
    env.close()
    raw.close()


def test_speed_reward_and_crash_penalty(slot_dir):
    env = _env(slot_dir, {"observation": {"type": "vector"}, "normalise_actions": True, "max_steps": 15,
                          "reward": {"proximity": 0, "lane": 0, "offroad": 0, "speed": 1.0, "crash": 7.0}})
    env.reset(seed=1)
    for _ in range(15):
        obs, reward, term, trunc, info = env.step(np.array([1 / 3, 0.0], dtype=np.float32))
        if term or trunc:
            break
        assert reward == pytest.approx(float(obs[0]), abs=1e-6)  # speed / 30, the vector's first entry
    crashed = info["result"]["outcome"] in ("collision", "off_road")
    assert reward == pytest.approx(float(obs[0]) - (7.0 if crashed else 0.0), abs=1e-6)
    env.close()


# -- render ----------------------------------------------------------------------------------------


def test_topdown_render_shows_the_road_the_ego_and_traffic(slot_dir):
    env = _env(slot_dir, render_mode="rgb_array")
    env.reset(seed=2)
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == (*TOPDOWN_SIZE, 3)
    colours = {k: (img == np.array(c, np.uint8)).all(-1) for k, c in TOPDOWN_COLOURS.items()}
    assert colours["road"].mean() > 0.2 and colours["marking"].any() and colours["other"].any()
    ego = np.argwhere(colours["ego"])
    assert 30 < len(ego) < 400  # a car of ~4.5 x 1.8 m at 5 px/m
    assert abs(ego[:, 1].mean() - TOPDOWN_SIZE[1] / 2) < 20  # in the middle along x
    env.close()


def test_raster_render_view(slot_dir):
    env = _env(slot_dir, {"render": "raster"}, render_mode="rgb_array")
    env.reset(seed=2)
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == (117 * 3, 24 * 3, 3)
    assert (img == 255).all(axis=-1).any()  # the ego footprint in white
    env.close()


# -- the features extractor (torch only) -----------------------------------------------------------


def test_raster_encoder_shapes_and_the_padding_is_ignored():
    from cosim.learn.rl import RasterEncoder

    enc = RasterEncoder(frames=4, width=36, vector_dim=43, features_dim=32, vector_features=16)
    img = torch.randint(0, 256, (3, 16, 117, 36), dtype=torch.uint8)
    out = enc(img, torch.zeros(3, 43))
    assert out.shape == (3, enc.out_dim) == (3, 48)
    padded = img.clone()
    padded[..., :6] = 255
    assert torch.equal(enc(padded, torch.zeros(3, 43)), out)  # the zero columns are cropped away
    assert torch.allclose(enc(img.float() / 255, torch.zeros(3, 43)), out)  # uint8 or SB3's floats
    image_only = RasterEncoder(frames=2, width=24, features_dim=20)
    assert image_only(torch.rand(5, 8, 117, 24)).shape == (5, 20)
    with pytest.raises(ValueError, match=r"image: expected \(B, 8, 117, 24\)"):
        image_only(torch.rand(5, 8, 117, 36))
    with pytest.raises(ValueError, match=r"vector: expected \(3, 43\)"):
        enc(img)


def test_raster_encoder_takes_a_shipped_policys_frame_encoder():
    from cosim.learn.rl import RasterEncoder
    from ppuu.models.policy import load_policy, shipped_policy

    policy = load_policy(shipped_policy("cfm-km-pl"))
    enc = RasterEncoder(frames=4, pretrained="cfm-km-pl", freeze=True)
    theirs = policy.frame_encoder.state_dict()
    for name, p in enc.frame_encoder.state_dict().items():
        assert torch.equal(p, theirs[name]), name
    assert not any(p.requires_grad for p in enc.frame_encoder.parameters())
    assert all(p.requires_grad for p in enc.mixer.parameters())


def test_encoder_for_the_envs_spaces(slot_dir):
    from cosim.learn.rl import encoder_for_space

    env = _env(slot_dir, RL_CONFIGS["image+vector"])
    enc = encoder_for_space(env.observation_space, features_dim=24)
    obs, _ = env.reset(seed=1)
    batch = {k: torch.as_tensor(v)[None] for k, v in obs.items()}
    assert enc(batch["image"], batch["vector"]).shape == (1, enc.out_dim)
    with pytest.raises(ValueError, match="needs an 'image' observation"):
        encoder_for_space(gym.spaces.Dict({"vector": env.observation_space["vector"]}))
    env.close()


def test_importing_cosim_imports_neither_sb3_nor_cosim_rl():
    code = ("import sys, cosim, cosim.runtime.env; print('cosim.learn.rl' in sys.modules); "
            "import cosim.learn.rl; print('stable_baselines3' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         check=True)
    assert out.stdout.split() == ["False", "False"]


# -- stable-baselines3 -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(RL_CONFIGS))
def test_sb3_check_env_passes_without_a_warning(slot_dir, name):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env

    env = _env(slot_dir, {**RL_CONFIGS[name], "normalise_actions": True})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    env.close()


def test_sb3_warns_about_the_physical_action_space(slot_dir):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env

    env = _env(slot_dir, RL_CONFIGS["vector"])
    with pytest.warns(UserWarning, match="normalized Box action space"):
        check_env(env.unwrapped)
    env.close()


def test_sb3_ppo_with_the_extractor_trains_and_reloads(slot_dir, tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    from cosim.learn import rl

    env = _env(slot_dir, {**RL_CONFIGS["image+vector"], "normalise_actions": True, "max_steps": 30})
    model = sb3.PPO("MultiInputPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu",
                    policy_kwargs=rl.policy_kwargs(features_dim=32, vector_features=16, net_arch=[16]))
    assert isinstance(model.policy.features_extractor, rl.I80FeaturesExtractor)
    assert sum(p.numel() for p in model.policy.parameters()) < 200_000
    model.learn(total_timesteps=128)
    assert model.num_timesteps >= 128
    model.save(tmp_path / "ppo.zip")
    again = sb3.PPO.load(tmp_path / "ppo.zip", device="cpu")
    obs, _ = env.reset(seed=1)
    act = model.predict(obs, deterministic=True)[0]
    assert np.array_equal(again.predict(obs, deterministic=True)[0], act)
    env.close()


def test_sb3_cnn_policy_takes_the_padded_image(slot_dir):
    """The image is 36 columns wide, so SB3's own CnnPolicy (NatureCNN) works on it as it is."""
    sb3 = pytest.importorskip("stable_baselines3")
    env = _env(slot_dir, {**RL_CONFIGS["image"], "normalise_actions": True, "max_steps": 20})
    model = sb3.PPO("CnnPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu",
                    policy_kwargs={"features_extractor_kwargs": {"features_dim": 32}, "net_arch": [16]})
    model.learn(total_timesteps=32)
    assert model.num_timesteps >= 32
    env.close()


@pytest.mark.slow
def test_the_ppo_demo_writes_its_curve(slot_dir, tmp_path, load_script):
    pytest.importorskip("stable_baselines3")
    demo = load_script("sb3_ppo_demo")
    out = tmp_path / "demo"
    assert demo.main(["--data", str(slot_dir), "--minutes", "0.1", "--eval-egos", "1", "--n-steps", "64",
                      "--max-steps", "20", "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} >= {"episodes.csv", "eval.csv", "summary.json", "curve.png"}
