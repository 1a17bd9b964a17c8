"""The configuration of `cosim/I80-v0` (`cosim.runtime.env`), in highway-env's style: one `config` dict
whose keys, defaults and units `EnvConfig`, `ObservationConfig` and `RewardConfig` document
(`DEFAULT_CONFIG` as a dict), checked once by `env_config`: an unknown key or a bad value is a
`cosim.errors.InputError` (a ValueError) of one line naming it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np

from cosim.errors import InputError
from ppuu.observation import CONTEXT
from ppuu.raster_spec import DEFAULT_SPEC

LANE_WEIGHT = 0.2
OFFROAD_WEIGHT = 1.0
SPEED_REF = 30.0
"""[m/s] (108 km/h): a speed reward of weight w pays w per step at this speed."""
RASTER_COLUMNS = DEFAULT_SPEC.cols
"""Columns of a raster (24); an image observation pads them to its width."""
OBSERVATION_TYPES = ("rasters", "image", "vector", "image+vector")
RENDER_VIEWS = ("topdown", "raster")


@dataclass(frozen=True)
class ObservationConfig:
    """What the agent observes (`cosim.runtime.env`'s docstring shows each type's space)."""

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
    """Weights of the reward terms (`cosim.runtime.env`'s docstring): costs are per step, crash and success
    once."""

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
