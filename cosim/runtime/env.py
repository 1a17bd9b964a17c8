"""gymnasium environment `cosim/I80-v0`: one ego car on I-80 among replayed, SUMO-driven or
controller-driven traffic, on the co-simulation's one loop (`cosim.runtime.episode.Episode.steps`).

    env = gym.make("cosim/I80-v0", config={"observation": {"type": "image+vector"},
                                           "normalise_actions": True, "reward": {"speed": 1.0}})

Configuration (highway-env's style: one `config` dict, `DEFAULT_CONFIG` and the dataclasses below say what
every key means and its unit).  The keyword arguments slot, traffic, max_steps and normalise_actions are
shorthands of the config's keys of those names (giving one both ways is an error); an unknown key or a bad
value is a `cosim.errors.InputError` (a ValueError) of one line naming it: "config['reward']: unknown
key 'sped'; known: ...".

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
            `vector_features` names them: the ego's speed, acceleration, yaw rate, lane offset, heading
            relative to its lane, place across the road and along it; then the `neighbours` nearest
            vehicles within 60 m, each (present, dx, dy, dvx, dvy, length) in the ego's frame (x ahead, y
            left), nearest first, zero rows where there are fewer.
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

render_mode="rgb_array": a top-down view of the road around the ego (`render_topdown`: 224 x 512 px, 5
px/m, x to the right, the ego orange, the other cars grey, lane markings dark grey), or with config
"render": "raster" the ego's raster (351 x 72 px, PPUU's colours).  `gymnasium.wrappers.RecordVideo`
records either (it needs moviepy).

After an error inside a step (a non-finite action, a failed simulation) or a failed `reset` (bad options,
a vehicle logged too briefly, a start frame without context) no episode is running: every further `step`
raises until a `reset()` succeeds.  Several envs in one process work (the first simulation runs on
libsumo, the others over TraCI: `cosim.sim.sumo`); `AsyncVectorEnv` works with every start method.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, fields
from functools import lru_cache

import gymnasium as gym
import numpy as np

from cosim.errors import InputError
from cosim.runtime.episode import Episode, EpisodeConfig
from cosim.runtime.keys import episode_key
from cosim.runtime.specs import ControllerSpec
from ppuu.kinematics import ACTION_HIGH, ACTION_LOW, DT
from ppuu.observation import CENTRE, CONTEXT, REAR, shift
from ppuu.raster_spec import DEFAULT_SPEC

STATE_LOW = np.array([-1000.0, -200.0, -1.0, -1.0, -60.0], dtype=np.float32)
"""Bounds of a state row (x, y [m], u_x, u_y, v [m/s]): well beyond the network and any speed."""
STATE_HIGH = np.array([2000.0, 200.0, 1.0, 1.0, 100.0], dtype=np.float32)
LANE_WEIGHT = 0.2
OFFROAD_WEIGHT = 1.0
SPEED_REF = 30.0
"""[m/s] (108 km/h): a speed reward of weight w pays w per step at this speed."""
RASTER_COLUMNS = DEFAULT_SPEC.cols
"""Columns of a raster (24); an image observation pads them to its width."""
VECTOR_BOUND = 10.0
"""Every entry of the vector observation is clipped to +-this (scaled entries are about +-1)."""
LANE_HALF_WIDTH = 1.85
"""[m]: half a 3.7 m lane, the scale of the lane offset in the vector observation."""
OBSERVATION_TYPES = ("rasters", "image", "vector", "image+vector")
RENDER_VIEWS = ("topdown", "raster")


def _one_thread_after_fork() -> None:
    """In a forked child, torch must not use the OpenMP pool the parent started: GNU OpenMP's pool does
    not survive fork, and the child's first parallel op waits forever (issue 11: the README's
    AsyncVectorEnv hung in reset with the default fork context).  With one intra-op thread torch runs
    its ops inline and never touches the pool; the env's process shares its core with SUMO anyway."""
    import torch

    torch.set_num_threads(1)


os.register_at_fork(after_in_child=_one_thread_after_fork)


# -- configuration ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObservationConfig:
    """What the agent observes (the module docstring shows each type's space)."""

    type: str = "rasters"
    """'rasters' (a Dict of the 20 rasters and states), 'image', 'vector' or 'image+vector'."""
    frames: int = 4
    """Rasters stacked in an image observation (its channels: 4 * frames, fewer than its width and
    than 117, or SB3 takes the image for channels-last)."""
    stride: int = 1
    """Frames [of 0.1 s] between the stacked rasters (1: consecutive); 1 + stride * (frames - 1) <= 20."""
    width: int = 36
    """Columns of an image observation: the raster's 24 and zero columns on both sides (36: SB3's
    minimum for `CnnPolicy`; 24: no padding)."""
    neighbours: int = 6
    """Nearest vehicles in the vector observation (6 entries each)."""

    def check(self) -> None:
        where = "config['observation']"
        _choice(self.type, OBSERVATION_TYPES, f"{where}['type']")
        for name in ("frames", "stride", "width"):
            _positive_int(getattr(self, name), f"{where}[{name!r}]")
        _nonnegative_int(self.neighbours, f"{where}['neighbours']")
        if 1 + self.stride * (self.frames - 1) > CONTEXT:
            raise InputError(f"{where}: frames {self.frames} every {self.stride} span more than the "
                             f"{CONTEXT} rasters kept (1 + stride * (frames - 1) <= {CONTEXT})")
        if self.width < RASTER_COLUMNS or (self.width - RASTER_COLUMNS) % 2:
            raise InputError(f"{where}['width']: {RASTER_COLUMNS} or more, padded equally on both sides "
                             f"(an even excess), got {self.width}")
        if 4 * self.frames >= min(self.width, DEFAULT_SPEC.rows):
            raise InputError(f"{where}: {4 * self.frames} channels (4 * frames) must be fewer than the "
                             f"width {self.width}, or SB3 takes the image for channels-last")


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the reward terms (module docstring): costs are per step, crash and success once."""

    proximity: float = 1.0
    """Weight of PPUU's proximity cost (in [0, 1] per step)."""
    lane: float = LANE_WEIGHT
    """Weight of PPUU's lane cost (in [0, 1] per step)."""
    offroad: float = OFFROAD_WEIGHT
    """Weight of PPUU's off-road cost (in [0, 1] per step)."""
    speed: float = 0.0
    """Reward per step at SPEED_REF (30 m/s), linear in the speed [per step per SPEED_REF]."""
    crash: float = 0.0
    """Penalty at a collision or leaving the road (the step that ends the episode)."""
    success: float = 0.0
    """Bonus at reaching the success line."""

    def check(self) -> None:
        for f in fields(self):
            _finite(getattr(self, f.name), f"config['reward'][{f.name!r}]")


@dataclass(frozen=True)
class EnvConfig:
    """Everything `gym.make("cosim/I80-v0", config={...})` accepts (`DEFAULT_CONFIG` as a dict)."""

    slot: str = "0500-0515"
    """NGSIM slot whose log drives the traffic and gives the egos."""
    traffic: str = "replay"
    """Traffic mix (`run_cosim.py --traffic`'s grammar)."""
    max_steps: int | None = 1500
    """Controlled steps [of 0.1 s] before a timeout (truncated); None: the log's end only."""
    success_x: float | None = None
    """The ego succeeds when its front passes this x [m] (inf: survive the timeout); None: the strict
    protocol's line (`cosim.runtime.episode.SUCCESS_X`, 466.9 m)."""
    vehicles: tuple[int, ...] | None = None
    """Ids of the egos a reset without options draws from (None: every episode vehicle of the slot)."""
    normalise_actions: bool = False
    """Action space [-1, 1]^2, mapped affinely onto the physical bounds."""
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    render: str = "topdown"
    """What render() draws with render_mode='rgb_array': 'topdown' or 'raster'."""

    def to_dict(self) -> dict:
        return asdict(self)


DEFAULT_CONFIG: dict = EnvConfig().to_dict()
"""The configuration's keys and defaults (nested dicts for 'observation' and 'reward')."""


def _choice(value, options, where: str) -> None:
    if not isinstance(value, str) or value not in options:
        raise InputError(f"{where}: one of {', '.join(options)}, got {value!r}")


def _positive_int(value, where: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise InputError(f"{where}: a positive integer, got {value!r}")


def _nonnegative_int(value, where: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise InputError(f"{where}: an integer >= 0, got {value!r}")


def _finite(value, where: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating) \
            or not np.isfinite(value):
        raise InputError(f"{where}: a finite number, got {value!r}")


def _section(cls, given, where: str):
    """cls(**given) for a nested section, refusing unknown keys with one line naming them."""
    if isinstance(given, cls):
        return given
    if not isinstance(given, dict):
        raise InputError(f"{where}: a dict, got {type(given).__name__}")
    known = [f.name for f in fields(cls)]
    unknown = sorted(set(given) - set(known), key=str)
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; known: "
                         f"{', '.join(known)}")
    return cls(**given)


def env_config(config: dict | None = None, **shorthands) -> EnvConfig:
    """The checked `EnvConfig` of a config dict (missing keys take their defaults; nested 'observation'
    and 'reward' dicts may give some of their keys) and the constructor's shorthand keywords (None: not
    given).  InputError, one line naming the key, on an unknown key or a bad value."""
    if config is not None and not isinstance(config, dict):
        raise InputError(f"config: a dict, got {type(config).__name__}")
    config = dict(config or {})
    for name, value in shorthands.items():
        if value is None:
            continue
        if name in config and config[name] != value:
            raise InputError(f"config: {name} given twice (keyword {value!r}, config {config[name]!r})")
        config[name] = value
    known = [f.name for f in fields(EnvConfig)]
    unknown = sorted(set(config) - set(known), key=str)
    if unknown:
        raise InputError(f"config: unknown key(s) {', '.join(map(repr, unknown))}; known: {', '.join(known)}")
    if "observation" in config:
        config["observation"] = _section(ObservationConfig, config["observation"], "config['observation']")
    if "reward" in config:
        config["reward"] = _section(RewardConfig, config["reward"], "config['reward']")
    if config.get("vehicles") is not None:
        vehicles = config["vehicles"]
        if isinstance(vehicles, str | bytes) or not hasattr(vehicles, "__iter__"):
            raise InputError(f"config['vehicles']: a list of vehicle ids, got {vehicles!r}")
        vehicles = tuple(vehicles)
        for v in vehicles:
            _nonnegative_int(v, "config['vehicles']")
        if not vehicles:
            raise InputError("config['vehicles']: an empty list (None: every episode vehicle)")
        config["vehicles"] = tuple(int(v) for v in vehicles)
    cfg = EnvConfig(**config)
    if not isinstance(cfg.slot, str):
        raise InputError(f"config['slot']: a slot name such as '0500-0515', got {cfg.slot!r}")
    if not isinstance(cfg.traffic, str):
        raise InputError(f"config['traffic']: a traffic mix such as 'replay', got {cfg.traffic!r}")
    if cfg.max_steps is not None:
        _positive_int(cfg.max_steps, "config['max_steps']")
    if cfg.success_x is not None and (isinstance(cfg.success_x, bool)
                                      or not isinstance(cfg.success_x, int | float | np.integer | np.floating)
                                      or np.isnan(cfg.success_x)):
        raise InputError(f"config['success_x']: a number [m] (inf: none) or None, got {cfg.success_x!r}")
    if not isinstance(cfg.normalise_actions, bool | np.bool_):
        raise InputError(f"config['normalise_actions']: True or False, got {cfg.normalise_actions!r}")
    _choice(cfg.render, RENDER_VIEWS, "config['render']")
    cfg.observation.check()
    cfg.reward.check()
    return cfg


# -- observations ----------------------------------------------------------------------------------


def vector_features(neighbours: int) -> tuple[str, ...]:
    """Names of the vector observation's entries (with `neighbours` nearest vehicles), in order, each
    with its scale: entry = quantity / scale."""
    ego = ("speed/30m/s", "accel/9m/s2", "yaw_rate/1rad/s", "lane_offset/1.85m", "lane_heading_error/0.5rad",
           "road_y/half_width", "road_x/length")
    per = ("present", "dx/50m", "dy/10m", "dvx/10m/s", "dvy/10m/s", "length/10m")
    return ego + tuple(f"n{k}.{p}" for k in range(neighbours) for p in per)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """Signed angle [rad] from unit vector a to unit vector b (+ counter-clockwise, i.e. left)."""
    return float(np.arctan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1]))


def vector_observation(obs, bounds, neighbours: int) -> np.ndarray:
    """The vector observation (7 + 6 * neighbours,) float32 of agent 0 of a `ppuu.observation.Observation`
    on a road of `bounds` (x0, y0, x1, y1) [m] (`vector_features` names the entries)."""
    states = obs.states[0]
    x, y, ux, uy, v = (float(s) for s in states[-1])
    u = np.array([ux, uy])
    prev = states[-2] if len(states) > 1 else states[-1]
    accel = (v - float(prev[4])) / DT
    yaw_rate = _angle(np.asarray(prev[2:4], float), u) / DT
    heading_error = _angle(np.asarray(obs.lane_heading[0], float), u)
    x0, y0, x1, y1 = bounds
    ego = [v / SPEED_REF, accel / 9.0, yaw_rate, float(obs.lane_offset[0]) / LANE_HALF_WIDTH,
           heading_error / 0.5, (y - 0.5 * (y0 + y1)) / (0.5 * (y1 - y0)), (x - x0) / (x1 - x0)]
    out = np.zeros(7 + 6 * neighbours)
    out[:7] = ego
    nb = obs.neighbours
    valid = np.asarray(nb.valid[0], bool)
    if neighbours and valid.any():
        centre = shift(np.array([x, y]), u, float(obs.length[0]), REAR, CENTRE)
        left = np.array([-uy, ux])
        d = np.asarray(nb.centre[0], float)[valid] - centre
        dx, dy = d @ u, d @ left
        vel = np.asarray(nb.heading[0], float)[valid] * np.asarray(nb.speed[0], float)[valid, None] - v * u
        order = np.argsort(dx * dx + dy * dy, kind="stable")[:neighbours]
        rows = np.stack([np.ones(len(order)), dx[order] / 50.0, dy[order] / 10.0, (vel[order] @ u) / 10.0,
                         (vel[order] @ left) / 10.0, np.asarray(nb.length[0], float)[valid][order] / 10.0], 1)
        out[7 : 7 + rows.size] = rows.ravel()
    return np.clip(out, -VECTOR_BOUND, VECTOR_BOUND).astype(np.float32)


def image_observation(rasters: np.ndarray, frames: int, stride: int, width: int) -> np.ndarray:
    """(4 * frames, 117, width) uint8: of the rasters (CONTEXT, 4, 117, 24) (oldest first) the last
    `frames`, `stride` apart, oldest first, stacked along the channels and padded with zero columns."""
    last = len(rasters) - 1
    picked = rasters[[last - stride * (frames - 1 - j) for j in range(frames)]]
    img = picked.reshape(frames * picked.shape[1], *picked.shape[2:])
    pad = (width - img.shape[-1]) // 2
    if pad:
        img = np.pad(img, ((0, 0), (0, 0), (pad, pad)))
    return np.ascontiguousarray(img)


# -- the top-down view -----------------------------------------------------------------------------

TOPDOWN_PX_PER_M = 5
"""Scale of the top-down view [px/m]."""
TOPDOWN_SIZE = (224, 512)
"""(rows, columns) of the top-down view [px]: 44.8 m across the road (all of it), 102.4 m along; both
multiples of 16, as video encoders like."""
TOPDOWN_COLOURS = {"offroad": (196, 212, 190), "road": (235, 235, 235), "marking": (89, 89, 89),
                   "other": (140, 140, 156), "ego": (255, 127, 14)}
"""RGB of the top-down view (the cars' are the video's: `cosim.eval.video.CONTROLLER_COLOURS`)."""


@lru_cache(maxsize=4)
def _road_image(roadmap) -> tuple[np.ndarray, float, float]:
    """(image (rows, cols, 3) uint8 of the whole network at TOPDOWN_PX_PER_M, x of column 0's left edge,
    y of row 0's top edge [m]): drivable area, off-road and lane markings (dashed ones 3 m on, 9 m off).
    Drawn once per road map (about a second)."""
    ppm = TOPDOWN_PX_PER_M
    x0, y0, x1, y1 = (float(b) for b in roadmap.bounds)
    rows = TOPDOWN_SIZE[0]
    top = 0.5 * (y0 + y1) + rows / (2 * ppm)
    left = x0 - TOPDOWN_SIZE[1] / ppm
    cols = int(np.ceil((x1 - left) * ppm)) + TOPDOWN_SIZE[1]
    xs = left + (np.arange(cols) + 0.5) / ppm
    ys = top - (np.arange(rows) + 0.5) / ppm
    gx, gy = np.meshgrid(xs, ys)
    inside = np.asarray(roadmap.contains(np.stack([gx.ravel(), gy.ravel()], 1))).reshape(rows, cols)
    img = np.empty((rows, cols, 3), dtype=np.uint8)
    img[:] = TOPDOWN_COLOURS["offroad"]
    img[inside] = TOPDOWN_COLOURS["road"]
    for m in roadmap.markings:
        pts = np.asarray(m.points, float)
        seg = np.diff(pts, axis=0)
        lengths = np.hypot(seg[:, 0], seg[:, 1])
        s_start = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        for p, d, n, s0 in zip(pts[:-1], seg, lengths, s_start, strict=True):
            t = np.arange(0.0, n, 0.5 / ppm)
            if m.kind == "dashed":
                t = t[np.mod(s0 + t, 12.0) < 3.0]
            q = p + t[:, None] / max(n, 1e-9) * d
            c = np.floor((q[:, 0] - left) * ppm).astype(int)
            r = np.floor((top - q[:, 1]) * ppm).astype(int)
            ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
            img[r[ok], c[ok]] = TOPDOWN_COLOURS["marking"]
    return img, left, top


def _fill_box(img: np.ndarray, left: float, top: float, centre, heading, length: float, width: float,
              colour) -> None:
    """Paint the pixels of `img` (whose pixel (0, 0) has its top-left corner at x = left, y = top [m])
    whose centres lie in the box."""
    ppm = TOPDOWN_PX_PER_M
    reach = 0.5 * float(np.hypot(length, width))
    c0 = max(int(np.floor((centre[0] - reach - left) * ppm)), 0)
    c1 = min(int(np.ceil((centre[0] + reach - left) * ppm)), img.shape[1])
    r0 = max(int(np.floor((top - centre[1] - reach) * ppm)), 0)
    r1 = min(int(np.ceil((top - centre[1] + reach) * ppm)), img.shape[0])
    if c0 >= c1 or r0 >= r1:
        return
    px = left + (np.arange(c0, c1) + 0.5) / ppm - centre[0]
    py = top - (np.arange(r0, r1) + 0.5) / ppm - centre[1]
    gx, gy = np.meshgrid(px, py)
    along = gx * heading[0] + gy * heading[1]
    across = -gx * heading[1] + gy * heading[0]
    inside = (np.abs(along) <= 0.5 * length) & (np.abs(across) <= 0.5 * width)
    img[r0:r1, c0:c1][inside] = colour


def render_topdown(roadmap, obs) -> np.ndarray:
    """(224, 512, 3) uint8 RGB top-down view of agent 0 of a `ppuu.observation.Observation` and its
    neighbours (the vehicles within 60 m of the ego: all the view holds but for its far corners when the
    ego drives near an edge of the road): the whole width of the road, the ego in the middle of +-51.2 m
    along x, x to the right, y up, TOPDOWN_PX_PER_M pixels a metre."""
    road, left, top = _road_image(roadmap)
    ppm = TOPDOWN_PX_PER_M
    state = obs.states[0, -1]
    heading = np.asarray(state[2:4], float)
    length, width = float(obs.length[0]), float(obs.width[0])
    centre = shift(np.asarray(state[:2], float), heading, length, REAR, CENTRE)
    view_left = float(centre[0]) - 0.5 * TOPDOWN_SIZE[1] / ppm
    c0 = int(np.clip(round((view_left - left) * ppm), 0, road.shape[1] - TOPDOWN_SIZE[1]))
    img = road[:, c0 : c0 + TOPDOWN_SIZE[1]].copy()
    view_left = left + c0 / ppm
    nb = obs.neighbours
    for k in np.flatnonzero(np.asarray(nb.valid[0], bool)).tolist():
        _fill_box(img, view_left, top, nb.centre[0, k], nb.heading[0, k], float(nb.length[0, k]),
                  float(nb.width[0, k]), TOPDOWN_COLOURS["other"])
    _fill_box(img, view_left, top, centre, heading, length, width, TOPDOWN_COLOURS["ego"])
    return img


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
