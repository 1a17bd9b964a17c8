"""gymnasium environment `cosim/I80-v0`: one ego car on I-80 among replayed, SUMO-driven or
controller-driven traffic, on the co-simulation's one loop (`cosim.episode.Episode.steps`).

Observation (Dict):
  rasters  (20, 4, 117, 24) uint8   the last 20 ego rasters: lanes, vehicles, off-road, ego footprint
  states   (20, 5) float32          the last 20 ego states: rear-centre x, y [m], unit heading, speed [m/s]
Action: Box (a0, a1): acceleration [m/s^2] in [-9, 4.5] and turning strength [rad/s] in [-1, 1]
(ppuu.kinematics.ACTION_LOW / ACTION_HIGH); out-of-range actions are clipped, non-finite ones are an
error.  The speed never goes below 0 (a held brake stops the car; `cosim.traffic.controlled`).
Reward: -(proximity + 0.2 lane + 1.0 off-road), PPUU's cost with its weights (reference §4), per step.
terminated: collision, off-road or success; truncated: timeout or the log running out.  `info` carries the
step's cost terms and, at the end, the episode's result record (`info["result"]`, a dict).

traffic: the grammar of `run_cosim.py --traffic` (`replay`, `sumo`, `idm`, `replay:0.5,idm:0.5`, ...;
checked when the env is made).  reset(seed=..., options={"vehicle_id": ID, "start_frame": F}) picks the
ego; without options the env's seeded generator draws one of the slot's episode vehicles.  Both values
must be integers (31 or 31.0, not 31.7); any other option key is a ValueError naming the known ones.

After an error inside a step (a non-finite action, a failed simulation) or a failed `reset` (bad options,
a vehicle logged too briefly, a start frame without context) no episode is running: every further `step`
raises until a `reset()` succeeds.  Several envs in one process work (the first simulation runs on
libsumo, the others over TraCI: `cosim.sumo`); `AsyncVectorEnv` works with every start method.
"""

from __future__ import annotations

import os
from dataclasses import asdict

import gymnasium as gym
import numpy as np

from cosim.episode import Episode, EpisodeConfig
from cosim.results import EpisodeKey
from ppuu.kinematics import ACTION_HIGH, ACTION_LOW
from ppuu.observation import CONTEXT
from ppuu.raster_spec import DEFAULT_SPEC

STATE_LOW = np.array([-1000.0, -200.0, -1.0, -1.0, -60.0], dtype=np.float32)
"""Bounds of a state row (x, y [m], u_x, u_y, v [m/s]): well beyond the network and any speed."""
STATE_HIGH = np.array([2000.0, 200.0, 1.0, 1.0, 100.0], dtype=np.float32)
LANE_WEIGHT = 0.2
OFFROAD_WEIGHT = 1.0


def _one_thread_after_fork() -> None:
    """In a forked child, torch must not use the OpenMP pool the parent started: GNU OpenMP's pool does
    not survive fork, and the child's first parallel op waits forever (issue 11: the README's
    AsyncVectorEnv hung in reset with the default fork context).  With one intra-op thread torch runs
    its ops inline and never touches the pool; the env's process shares its core with SUMO anyway."""
    import torch

    torch.set_num_threads(1)


os.register_at_fork(after_in_child=_one_thread_after_fork)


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
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, slot: str = "0500-0515", traffic: str = "replay", data_dir: str | None = None,
                 max_steps: int = 1500, render_mode: str | None = None) -> None:
        from cosim.specs import validate_traffic
        from cosim.world import get_world

        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}: expected None or 'rgb_array'")
        self.traffic = validate_traffic(traffic)
        self.world = get_world(data_dir)
        self.slot = slot
        self.config = EpisodeConfig(max_steps=max_steps)
        self.render_mode = render_mode
        spec = DEFAULT_SPEC
        self.observation_space = gym.spaces.Dict({
            "rasters": gym.spaces.Box(0, 255, (CONTEXT, 4, spec.rows, spec.cols), dtype=np.uint8),
            "states": gym.spaces.Box(np.tile(STATE_LOW, (CONTEXT, 1)), np.tile(STATE_HIGH, (CONTEXT, 1)),
                                     dtype=np.float32),
        })
        self.action_space = gym.spaces.Box(np.array(ACTION_LOW, dtype=np.float32),
                                           np.array(ACTION_HIGH, dtype=np.float32), dtype=np.float32)
        self._vehicles = self.world.episode_vehicles(slot)
        self._identity = self.world.identity(slot)
        self._traffic_controllers: dict = {}
        """Traffic controllers, built once and kept across episodes (per-agent state follows ids)."""
        self._episode: Episode | None = None
        self._loop = None
        self._obs: dict | None = None
        self._failed: str = ""

    def _take(self, obs) -> dict:
        # The loop's observation is a view of its ring buffers: copy what the agent may keep.
        self._obs = {"rasters": np.array(obs.rasters[0]), "states": np.array(obs.states[0])}
        return self._obs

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
        key = EpisodeKey(self.slot, vid, "external", self.traffic, sumo_seed, start, **self._identity)
        self._episode = Episode(self.world, key, _External(), self.config,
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
        action = np.asarray(action, dtype=np.float64).reshape(1, 2)
        if not np.all(np.isfinite(action)):
            self._fail(f"non-finite action {action[0].tolist()}")
            raise ValueError(f"action must be finite, got {action[0].tolist()}; the episode is over, "
                             f"call reset()")
        action = np.clip(action, ACTION_LOW, ACTION_HIGH)
        terminated = truncated = False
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
            self._obs = {k: v.copy() for k, v in self._obs.items()}
        except Exception as exc:
            self._fail(f"{type(exc).__name__}: {exc}")
            raise
        costs = self._episode.last_costs
        info.update(costs)
        reward = -(costs.get("proximity", 0.0) + LANE_WEIGHT * costs.get("lane", 0.0)
                   + OFFROAD_WEIGHT * costs.get("offroad", 0.0))
        return self._obs, float(reward), terminated, truncated, info

    def _fail(self, why: str) -> None:
        self._failed = why
        if self._loop is not None:
            self._loop.close()
            self._loop = None

    def render(self):
        if self.render_mode != "rgb_array" or self._obs is None:
            return None
        from cosim.video import raster_to_rgb

        return raster_to_rgb(self._obs["rasters"][-1])

    def close(self):
        if self._loop is not None:
            self._loop.close()
            self._loop = None


def register() -> None:
    """Register `cosim/I80-v0` (idempotent).  gymnasium >= 1.0 has no plugin entry points, so
    `gym.make("cosim.env:cosim/I80-v0")` (which imports this module) or `import cosim.env` comes first."""
    if "cosim/I80-v0" not in gym.registry:
        gym.register(id="cosim/I80-v0", entry_point="cosim.env:I80Env")


register()
