"""gymnasium environment `cosim/I80-v0`: one ego car on I-80 among replayed, SUMO-driven or
controller-driven traffic, on the co-simulation's one loop (`cosim.runtime.episode.Episode.steps`).

    env = gym.make("cosim/I80-v0", config={"observation": {"type": "image+vector"},
                                           "normalise_actions": True, "reward": {"speed": 1.0}})

Configuration (`cosim.runtime.env_config`; highway-env's style: one `config` dict, `DEFAULT_CONFIG` and
the dataclasses there say what every key means and its unit).  The keyword arguments slot, traffic,
max_steps and normalise_actions are shorthands of the config's keys of those names (giving one both ways is
an error); an unknown key or a bad value is a `cosim.errors.InputError` (a ValueError) of one line naming
it: "config['reward']: unknown key 'sped'; known: ...".

Observation (`ObservationConfig.type`):
  "rasters" (default, a Dict): rasters (20, 4, 117, 24) uint8, the last 20 ego rasters (lanes, vehicles,
            off-road, ego footprint); states (20, 5) float32, the last 20 ego states (rear-centre x, y [m],
            unit heading, speed [m/s]).  What PPUU's policies see.
  "image"   (a Box SB3 treats as a channels-first image): (4 * frames, 117, width) uint8, the last `frames`
            rasters (every `stride`-th, oldest first) stacked along the channels, padded with zero columns
            to `width` (36 by default: SB3's `CnnPolicy` needs 36 x 36 at least; `cosim.learn.rl`'s extractor
            crops the padding away).
  "vector"  (a Box (7 + 6 * neighbours,) float32, every entry scaled to about [-1, 1], clipped to
            +-VECTOR_BOUND): the structured fields a controller gets (`ppuu.observation.Observation`),
            `cosim.runtime.env_observations.vector_features` names them: the ego's speed, acceleration,
            yaw rate, lane offset, heading relative to its lane, place across the road and along it; then
            the `neighbours` nearest vehicles within 60 m, each (present, dx, dy, dvx, dvy, length) in the
            ego's frame (x ahead, y left), nearest first, zero rows where there are fewer.
  "image+vector": a Dict of both ("image", "vector"): SB3's `MultiInputPolicy`.
Action: Box (a0, a1): acceleration [m/s^2] in [-9, 4.5] and turning strength [rad/s] in [-1, 1]
(ppuu.kinematics.ACTION_LOW / ACTION_HIGH); with normalise_actions=True a Box [-1, 1]^2 mapped affinely
onto those bounds (-1 -> low, +1 -> high, 0 -> their middle: a0 = -2.25 m/s^2, a1 = 0), as
`gymnasium.wrappers.RescaleAction` would.  Out-of-range actions are clipped, non-finite ones are an
error.  The speed never goes below 0 (a held brake stops the car; `cosim.sim.traffic.controlled`).
Reward per step (`RewardConfig`): -(proximity * c_prox + lane * c_lane + offroad * c_off) (PPUU's cost,
weights 1, 0.2, 1 by default: reference §4) + speed * v / SPEED_REF, and at the end - crash (a collision
or leaving the road) or + success.  With the defaults (speed, crash and success 0) every reward is <= 0,
PPUU's cost: an agent that minimises it learns to end the episode early, so a learning setup gives
speed (or success) a weight and crashes a penalty (docs/rl.md).
terminated: collision, off-road or success; truncated: timeout (`max_steps` controlled steps; the
registered spec's `max_episode_steps` is 1500 too: a larger max_steps needs
`gym.make(..., max_episode_steps=N)`) or the log running out.  `info` carries the step's cost terms and,
at the end, the episode's result record (`info["result"]`, a dict).

traffic: the grammar of `run_cosim.py --traffic` (`replay`, `sumo`, `idm`, `replay:0.5,idm:0.5`, ...;
checked when the env is made).  reset(seed=..., options={"vehicle_id": ID, "start_frame": F}) picks the
ego; without options the env's seeded generator draws one of the slot's episode vehicles (or of the
config's `vehicles`).  Both values must be integers (31 or 31.0, not 31.7); any other option key is a
ValueError naming the known ones.

render_mode="rgb_array": a top-down view of the road around the ego
(`cosim.runtime.env_topdown.render_topdown`: 224 x 512 px, 5 px/m, x to the right, the ego orange, the
other cars grey, lane markings dark grey), or with config "render": "raster" the ego's raster (351 x 72
px, PPUU's colours).  `gymnasium.wrappers.RecordVideo` records either (it needs moviepy).

After an error inside a step (a non-finite action, a failed simulation) or a failed `reset` (bad options,
a vehicle logged too briefly, a start frame without context) no episode is running: every further `step`
raises until a `reset()` succeeds.  Several envs in one process work (the first simulation runs on
libsumo, the others over TraCI: `cosim.sim.sumo`); `AsyncVectorEnv` works with every start method.
"""

from __future__ import annotations

import os
from dataclasses import asdict

import gymnasium as gym
import numpy as np

from cosim.errors import InputError
from cosim.runtime.env_config import SPEED_REF, EnvConfig, ObservationConfig, env_config
from cosim.runtime.env_observations import VECTOR_BOUND, image_observation, vector_observation
from cosim.runtime.env_topdown import render_topdown
from cosim.runtime.episode import Episode, EpisodeConfig
from cosim.runtime.keys import episode_key
from cosim.runtime.specs import ControllerSpec
from ppuu.kinematics import ACTION_HIGH, ACTION_LOW
from ppuu.observation import CONTEXT
from ppuu.raster_spec import DEFAULT_SPEC

STATE_LOW = np.array([-1000.0, -200.0, -1.0, -1.0, -60.0], dtype=np.float32)
"""Bounds of a state row (x, y [m], u_x, u_y, v [m/s]): well beyond the network and any speed."""
STATE_HIGH = np.array([2000.0, 200.0, 1.0, 1.0, 100.0], dtype=np.float32)


def _one_thread_after_fork() -> None:
    """In a forked child, torch must not use the OpenMP pool the parent started: GNU OpenMP's pool does
    not survive fork, and the child's first parallel op waits forever (issue 11: the README's
    AsyncVectorEnv hung in reset with the default fork context).  With one intra-op thread torch runs
    its ops inline and never touches the pool; the env's process shares its core with SUMO anyway."""
    import torch

    torch.set_num_threads(1)


os.register_at_fork(after_in_child=_one_thread_after_fork)


# -- the env ---------------------------------------------------------------------------------------


class _External:
    """The ego's controller is the agent outside the env."""

    name = "external"

    def reset(self, ids=()) -> None:
        pass


RESET_OPTIONS = ("vehicle_id", "start_frame")
"""The keys `reset(options=...)` understands."""


def _integer(options: dict, name: str) -> int | None:
    """options[name] as an int (None if absent); ValueError for a non-integer (31.7, '31', True)."""
    value = options.get(name)
    if value is None:
        return None
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"reset options: {name} must be an integer, got {value!r}")
    if isinstance(value, float | np.floating) and not (np.isfinite(value) and float(value).is_integer()):
        raise ValueError(f"reset options: {name} must be an integer, got {value!r}")
    return int(value)


class I80Env(gym.Env):
    """The env of the module docstring.  `config`: a dict of `EnvConfig`'s keys (DEFAULT_CONFIG); the
    keywords slot, traffic, max_steps and normalise_actions are shorthands of its keys (None: not given,
    the config's or the default)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, slot: str | None = None, traffic: str | None = None, data_dir: str | None = None,
                 max_steps: int | None = None, render_mode: str | None = None,
                 normalise_actions: bool | None = None, config: dict | None = None) -> None:
        from cosim.runtime.specs import parse_traffic
        from cosim.runtime.world import get_world

        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}: expected None or 'rgb_array'")
        cfg = env_config(config, slot=slot, traffic=traffic, max_steps=max_steps,
                         normalise_actions=normalise_actions)
        self.settings = cfg
        """The checked configuration (`EnvConfig`); `config` is it as a dict."""
        self._traffic_spec = parse_traffic(cfg.traffic)
        self.traffic = self._traffic_spec.text
        self.world = get_world(data_dir)
        self.slot = cfg.slot
        self.episode_config = EpisodeConfig(max_steps=cfg.max_steps,
                                            success_x=None if cfg.success_x is None else float(cfg.success_x))
        self.render_mode = render_mode
        self.observation_space = self._observation_space(cfg.observation)
        low = np.array(ACTION_LOW, dtype=np.float32)
        high = np.array(ACTION_HIGH, dtype=np.float32)
        self._action_low, self._action_high = low.astype(np.float64), high.astype(np.float64)
        if cfg.normalise_actions:
            self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        else:
            self.action_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._vehicles = self.world.episode_vehicles(cfg.slot)
        if cfg.vehicles is not None:
            tracks = self.world.log(cfg.slot).tracks
            missing = [v for v in cfg.vehicles if v not in tracks]
            if missing:
                raise InputError(f"config['vehicles']: {missing[0]} is not a vehicle of slot {cfg.slot}")
            self._vehicles = np.array(cfg.vehicles, dtype=np.int64)
        self._bounds = tuple(float(b) for b in self.world.roadmap.bounds)
        self._traffic_controllers: dict = {}
        """Traffic controllers, built once and kept across episodes (per-agent state follows ids)."""
        self._episode: Episode | None = None
        self._loop = None
        self._obs = None
        self._seen = None
        """The last `Observation` of the ego, copied (for render and the speed reward)."""
        self._failed: str = ""

    @property
    def config(self) -> dict:
        """The configuration as a dict (highway-env's `env.config`); changing it changes nothing."""
        return self.settings.to_dict()

    @staticmethod
    def _observation_space(oc: ObservationConfig) -> gym.spaces.Space:
        spec = DEFAULT_SPEC
        image = gym.spaces.Box(0, 255, (4 * oc.frames, spec.rows, oc.width), dtype=np.uint8)
        vector = gym.spaces.Box(-VECTOR_BOUND, VECTOR_BOUND, (7 + 6 * oc.neighbours,), dtype=np.float32)
        if oc.type == "image":
            return image
        if oc.type == "vector":
            return vector
        if oc.type == "image+vector":
            return gym.spaces.Dict({"image": image, "vector": vector})
        return gym.spaces.Dict({
            "rasters": gym.spaces.Box(0, 255, (CONTEXT, 4, spec.rows, spec.cols), dtype=np.uint8),
            "states": gym.spaces.Box(np.tile(STATE_LOW, (CONTEXT, 1)), np.tile(STATE_HIGH, (CONTEXT, 1)),
                                     dtype=np.float32),
        })

    def _take(self, obs):
        # The loop's observation is a view of its ring buffers: copy what the agent (and render) may keep.
        from ppuu.observation import Neighbours, Observation

        nb = obs.neighbours
        self._seen = Observation(
            rasters=np.array(obs.rasters[:1]), states=np.array(obs.states[:1]),
            length=np.array(obs.length[:1]), width=np.array(obs.width[:1]),
            lane_offset=np.array(obs.lane_offset[:1]), lane_heading=np.array(obs.lane_heading[:1]),
            neighbours=Neighbours(*(np.array(a[:1]) for a in (nb.centre, nb.heading, nb.speed, nb.length,
                                                                 nb.width, nb.valid))))
        oc = self.settings.observation
        seen = self._seen
        if oc.type == "rasters":
            self._obs = {"rasters": seen.rasters[0], "states": seen.states[0]}
        else:
            image = vector = None
            if oc.type in ("image", "image+vector"):
                image = image_observation(seen.rasters[0], oc.frames, oc.stride, oc.width)
            if oc.type in ("vector", "image+vector"):
                vector = vector_observation(seen, self._bounds, oc.neighbours)
            self._obs = image if vector is None else vector if image is None else {"image": image,
                                                                                    "vector": vector}
        return self._obs

    def _copy_obs(self):
        if isinstance(self._obs, dict):
            return {k: v.copy() for k, v in self._obs.items()}
        return self._obs.copy()

    def physical_action(self, action) -> np.ndarray:
        """(a0 [m/s^2], a1 [rad/s]) float64 (2,) of an action of the action space (clipped to it; with
        normalise_actions: low + (u + 1) / 2 * (high - low), u clipped to [-1, 1])."""
        a = np.asarray(action, dtype=np.float64).reshape(2)
        if self.settings.normalise_actions:
            u = np.clip(a, -1.0, 1.0)
            return self._action_low + 0.5 * (u + 1.0) * (self._action_high - self._action_low)
        return np.clip(a, self._action_low, self._action_high)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.close()
        self._episode = None
        self._failed = ""
        try:
            return self._start(dict(options or {}))
        except BaseException as exc:  # no episode runs after a failed reset: step() says so
            self.close()
            self._episode = None
            self._failed = f"reset() failed: {type(exc).__name__}: {exc}"
            raise

    def _start(self, options: dict):
        unknown = sorted(set(options) - set(RESET_OPTIONS), key=str)
        if unknown:
            raise ValueError(f"reset options: unknown key(s) {', '.join(map(repr, unknown))}; known: "
                             f"{', '.join(RESET_OPTIONS)}")
        vid = _integer(options, "vehicle_id")
        start = _integer(options, "start_frame")
        if vid is None:
            vid = int(self._vehicles[self.np_random.integers(len(self._vehicles))])
        sumo_seed = int(self.np_random.integers(2**31 - 1))
        # No max_steps: the env's keys stay what they were (the episode's config holds the cap).
        key = episode_key(self.world, self.slot, vid, start, ControllerSpec("external"), self._traffic_spec,
                          seed=sumo_seed)
        self._episode = Episode(self.world, key, _External(), self.episode_config,
                                traffic_controllers=self._traffic_controllers)
        self._loop = self._episode.steps()
        try:
            obs = next(self._loop)
        except StopIteration as stop:
            self._loop = None
            raise RuntimeError(f"episode {key.id()} ended before the ego took over ({stop.value})") from None
        return self._take(obs), {"vehicle_id": vid}

    def step(self, action):
        if self._loop is None:
            if self._failed.startswith("reset() failed"):
                raise RuntimeError(f"no episode is running: {self._failed}; call reset() first")
            if self._failed:
                raise RuntimeError(f"the episode ended with an error ({self._failed}); call reset() to "
                                   f"start a new one")
            raise RuntimeError("no episode is running: call reset() before step() (also after an "
                               "episode ended)")
        raw = np.asarray(action, dtype=np.float64).reshape(1, 2)
        if not np.all(np.isfinite(raw)):
            self._fail(f"non-finite action {raw[0].tolist()}")
            raise ValueError(f"action must be finite, got {raw[0].tolist()}; the episode is over, "
                             f"call reset()")
        action = self.physical_action(raw[0])[None]
        terminated = truncated = False
        outcome = None
        info: dict = {}
        try:
            obs = self._loop.send(action)
            self._take(obs)
        except StopIteration as stop:
            outcome = stop.value
            terminated = outcome in ("collision", "off_road", "success")
            truncated = not terminated
            info["result"] = asdict(self._episode.result(outcome))
            self._loop = None
            # No new frame: return a copy of the last one (the agent may have kept the previous).
            self._obs = self._copy_obs()
        except Exception as exc:
            self._fail(f"{type(exc).__name__}: {exc}")
            raise
        costs = self._episode.last_costs
        info.update(costs)
        w = self.settings.reward
        reward = -(w.proximity * costs.get("proximity", 0.0) + w.lane * costs.get("lane", 0.0)
                   + w.offroad * costs.get("offroad", 0.0))
        if w.speed:
            # The speed after this step; at the episode's end (no new frame) the last one observed.
            reward += w.speed * float(self._seen.states[0, -1, 4]) / SPEED_REF
        if outcome in ("collision", "off_road"):
            reward -= w.crash
        elif outcome == "success":
            reward += w.success
        return self._obs, float(reward), terminated, truncated, info

    def _fail(self, why: str) -> None:
        self._failed = why
        if self._loop is not None:
            self._loop.close()
            self._loop = None

    def render(self):
        if self.render_mode != "rgb_array" or self._seen is None:
            return None
        if self.settings.render == "raster":
            from cosim.sim.render import raster_to_rgb

            return raster_to_rgb(self._seen.rasters[0, -1])
        return render_topdown(self.world.roadmap, self._seen)

    def close(self):
        if self._loop is not None:
            self._loop.close()
            self._loop = None


MAX_EPISODE_STEPS = EnvConfig.max_steps
"""The registered spec's `max_episode_steps` (gymnasium's TimeLimit): the env's default cap."""


def register() -> None:
    """Register `cosim/I80-v0` (idempotent).  gymnasium >= 1.0 has no plugin entry points, so
    `gym.make("cosim.runtime.env:cosim/I80-v0")` (which imports this module) or `import cosim.runtime.env`
    comes first."""
    if "cosim/I80-v0" not in gym.registry:
        gym.register(id="cosim/I80-v0", entry_point="cosim.runtime.env:I80Env",
                     max_episode_steps=MAX_EPISODE_STEPS)


register()
