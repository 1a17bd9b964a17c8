"""gymnasium environment `cosim/I80-v0`: one ego car on I-80 among replayed or SUMO-driven traffic.

Observation (Dict):
  rasters  (20, 4, 117, 24) uint8   the last 20 ego rasters: lanes, vehicles, off-road, ego footprint
  states   (20, 5) float32          the last 20 ego states: rear-centre x, y [m], unit heading, speed [m/s]
Action: Box (a0, a1): acceleration [m/s^2] in [-9, 4.5] and turning strength [rad/s] in [-1, 1]
(ppuu.kinematics.ACTION_LOW / ACTION_HIGH); out-of-range actions are clipped.
Reward: -(proximity + 0.2 lane + 1.0 off-road), PPUU's cost with its weights (reference §4), per step.
terminated: collision, off-road or success; truncated: timeout or the log running out.  `info` carries the
step's cost terms and, at the end, the episode's result record (`info["result"]`, a dict).

reset(seed=..., options={"vehicle_id": ID, "start_frame": F}) picks the ego; without options the env's
seeded generator draws one of the slot's episode vehicles.  One libsumo per process: use
gymnasium.vector.AsyncVectorEnv for several environments.
"""

from __future__ import annotations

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


class _External:
    """Placeholder controller: the agent outside the env acts."""

    name = "external"

    def reset(self, n: int) -> None:
        pass


class I80Env(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, slot: str = "0500-0515", traffic: str = "replay", data_dir: str | None = None,
                 max_steps: int = 1500, render_mode: str | None = None) -> None:
        from cosim.world import get_world

        self.world = get_world(data_dir)
        self.slot = slot
        self.traffic = traffic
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
        self._episode: Episode | None = None
        self._loop = None

    def _obs(self) -> dict:
        ep = self._episode
        return {"rasters": np.stack(ep.context_rasters), "states": np.stack(ep.context_states)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.close()
        options = options or {}
        vid = options.get("vehicle_id")
        if vid is None:
            vid = int(self._vehicles[self.np_random.integers(len(self._vehicles))])
        sumo_seed = int(self.np_random.integers(2**31 - 1))
        key = EpisodeKey(self.slot, int(vid), "external", self.traffic, sumo_seed, options.get("start_frame"))
        self._episode = Episode(self.world, key, _External(), self.config)
        self._loop = self._episode.steps()
        try:
            next(self._loop)
        except StopIteration as stop:
            raise RuntimeError(f"episode {key.id()} ended before the ego took over ({stop.value})") from None
        return self._obs(), {"vehicle_id": int(vid)}

    def step(self, action):
        if self._loop is None:
            raise RuntimeError("call reset() before step()")
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(1, 2), ACTION_LOW, ACTION_HIGH)
        terminated = truncated = False
        info: dict = {}
        try:
            self._loop.send(action)
        except StopIteration as stop:
            outcome = stop.value
            terminated = outcome in ("collision", "off_road", "success")
            truncated = not terminated
            info["result"] = asdict(self._episode.result(outcome))
            self._loop = None
        costs = self._episode.last_costs
        info.update(costs)
        reward = -(costs.get("proximity", 0.0) + LANE_WEIGHT * costs.get("lane", 0.0)
                   + OFFROAD_WEIGHT * costs.get("offroad", 0.0))
        return self._obs(), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array" or self._episode is None:
            return None
        from cosim.video import raster_to_rgb

        return raster_to_rgb(self._episode.context_rasters[-1])

    def close(self):
        if self._loop is not None:
            self._loop.close()
            self._loop = None


def register() -> None:
    if "cosim/I80-v0" not in gym.registry:
        gym.register(id="cosim/I80-v0", entry_point="cosim.env:I80Env")


register()
