"""Controllers behind one batched interface (DESIGN.md §5): `reset(ids)`, then `act(obs) -> (n, 2)`.

Actions are (a0 [m/s^2], a1 [rad/s]) as in ppuu.kinematics.  The same interface drives the ego and
controller-driven traffic: one `act` per step for all n agents a controller drives, whose ids are
`obs.ids`.  Agents enter and leave between steps, so any per-agent state (a planner's warm-start plan, a
policy's memory) is keyed by agent id, never by row: `reset(ids)` announces agents that start now,
and state under ids that no longer appear in `obs.ids` may be dropped.

Options: a controller factory declares what can be configured by taking frozen config dataclasses as
keyword arguments (`IdmController(idm=IdmConfig(), lane=LaneKeepingConfig())`); `config_fields` lists
their fields (nested dataclasses included) and `configure` turns 'name=value' overrides into those
keyword arguments, with one clear error for an unknown name or an unreadable value.  A factory that
takes a `checkpoint` argument accepts `name@path` specs.  Baselines here need no model:

* `ExpertController`: the log's own actions (fidelity gate: in replay traffic it reproduces the log);
* `KeepLaneController`: constant speed, steering along its lane's centre line;
* `IdmController`: the Intelligent Driver Model on the leader in its lane, plus the same lane keeping.

The planners (DFM-KM MPC, ...) live in ppuu.planning and register here.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ppuu.bounds import KEY as BOUNDS_KEY
from ppuu.bounds import Bounds, bounded, check
from ppuu.kinematics import ACTION_HIGH, ACTION_LOW
from ppuu.observation import CENTRE, REAR, Observation, shift


class Controller(Protocol):
    name: str

    def reset(self, ids: Sequence) -> None:
        """Agents `ids` start now (they entered, or a new episode began): forget any state held under
        these ids.  Leaving agents are not announced; state under ids absent from `obs.ids` may go."""

    def act(self, obs: Observation) -> np.ndarray:
        """(n, 2) actions for the n agents of `obs` (row i is agent obs.ids[i])."""


def clip_actions(actions: np.ndarray) -> np.ndarray:
    return np.clip(actions, ACTION_LOW, ACTION_HIGH)


def _angle(v: np.ndarray) -> np.ndarray:
    return np.arctan2(v[..., 1], v[..., 0])


@dataclass(frozen=True)
class LaneKeepingConfig:
    """A critically damped lateral controller on the lane centre line."""

    omega: float = bounded(0.6, 0.0, 10.0)
    """Natural frequency of the lateral response [rad/s]."""
    min_speed: float = bounded(3.0, 0.0, 60.0, lo_open=True)
    """Speed floor [m/s] in the offset gain (the gain ~ 1/v explodes at standstill)."""


def lane_keeping_turn(obs: Observation, cfg: LaneKeepingConfig = LaneKeepingConfig()) -> np.ndarray:
    """a1 [rad/s] that steers each agent back to its lane centre: -2w e_heading - w^2 offset / v."""
    heading = obs.state[:, 2:4]
    err = _angle(heading) - _angle(obs.lane_heading)
    err = (err + np.pi) % (2 * np.pi) - np.pi
    v = np.maximum(obs.state[:, 4], cfg.min_speed)
    return -2.0 * cfg.omega * err - cfg.omega**2 * obs.lane_offset / v


class ExpertController:
    """Replays the log's actions (requires `obs.expert_action`)."""

    name = "expert"
    needs_log = True
    """It can drive an agent only while the agent's log lasts (traffic it drives leaves at the log's end)."""

    def reset(self, ids: Sequence = ()) -> None:
        pass  # stateless

    def act(self, obs: Observation) -> np.ndarray:
        if obs.expert_action is None:
            raise ValueError("the expert controller needs the log's actions (obs.expert_action is None)")
        return np.asarray(obs.expert_action, dtype=np.float64)


class KeepLaneController:
    """Constant speed, steering along the lane."""

    name = "keep-lane"

    def __init__(self, lane: LaneKeepingConfig = LaneKeepingConfig()) -> None:
        self.lane = lane

    def reset(self, ids: Sequence = ()) -> None:
        pass  # stateless

    def act(self, obs: Observation) -> np.ndarray:
        a1 = lane_keeping_turn(obs, self.lane)
        return clip_actions(np.stack([np.zeros_like(a1), a1], axis=1))


@dataclass(frozen=True)
class IdmConfig:
    """Intelligent Driver Model parameters (Treiber et al.), highway values."""

    desired_speed: float = bounded(29.0, 0.0, 60.0, lo_open=True)
    """v0 [m/s] (65 mph is the I-80 limit); > 0 (the free-road term divides by it)."""
    time_headway: float = bounded(1.2, 0.0, 10.0)
    """T [s]."""
    min_gap: float = bounded(2.0, 0.0, 50.0)
    """s0 [m], bumper to bumper."""
    max_accel: float = bounded(1.5, 0.0, 10.0, lo_open=True)
    """a [m/s^2]."""
    comfort_decel: float = bounded(2.0, 0.0, 10.0, lo_open=True)
    """b [m/s^2]."""
    lane_band: float = bounded(1.6, 0.0, 10.0, lo_open=True)
    """A vehicle whose centre is within this lateral distance [m] of the agent's axis is in its lane."""
    lookahead: float = bounded(100.0, 0.0, 1000.0, lo_open=True)
    """Leaders farther than this [m] are ignored."""


def leaders(obs: Observation, cfg: IdmConfig) -> tuple[np.ndarray, np.ndarray]:
    """Bumper gap [m] (inf if none) and speed [m/s] of each agent's leader in its lane."""
    st = obs.state
    heading = st[:, 2:4]
    centre = shift(st[:, :2], heading, obs.length, REAR, CENTRE)
    nb = obs.neighbours
    if nb.centre.shape[1] == 0:
        return np.full(len(st), np.inf), np.zeros(len(st))
    d = nb.centre - centre[:, None, :]
    forward = np.einsum("nmk,nk->nm", d, heading)
    lateral = d[..., 1] * heading[:, None, 0] - d[..., 0] * heading[:, None, 1]
    gap = forward - 0.5 * (obs.length[:, None] + nb.length)
    ahead = nb.valid & (forward > 0) & (np.abs(lateral) < cfg.lane_band) & (gap < cfg.lookahead)
    gap = np.where(ahead, gap, np.inf)
    k = np.argmin(gap, axis=1)
    rows = np.arange(len(st))
    return gap[rows, k], np.where(np.isfinite(gap[rows, k]), nb.speed[rows, k], 0.0)


class IdmController:
    """IDM along the lane with lane keeping."""

    name = "idm"

    def __init__(self, idm: IdmConfig = IdmConfig(), lane: LaneKeepingConfig = LaneKeepingConfig()) -> None:
        self.idm = idm
        self.lane = lane

    def reset(self, ids: Sequence = ()) -> None:
        pass  # stateless

    def act(self, obs: Observation) -> np.ndarray:
        c = self.idm
        v = obs.state[:, 4]
        gap, v_lead = leaders(obs, c)
        s_star = c.min_gap + np.maximum(
            0.0, v * c.time_headway + v * (v - v_lead) / (2 * np.sqrt(c.max_accel * c.comfort_decel))
        )
        interaction = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
        a0 = c.max_accel * (1 - (v / c.desired_speed) ** 4 - interaction)
        a1 = lane_keeping_turn(obs, self.lane)
        return clip_actions(np.stack([a0, a1], axis=1))


CONTROLLERS: dict[str, Callable[..., Controller]] = {
    "expert": ExpertController,
    "keep-lane": KeepLaneController,
    "idm": IdmController,
}


DEFAULT_CHECKPOINTS: dict[str, Callable[[], object]] = {}
"""Controller name -> a function returning the path of the checkpoint its factory loads when given none
(a shipped one), for controllers that take a checkpoint."""


def register(name: str, factory: Callable[..., Controller],
             default_checkpoint: Callable[[], object] | None = None) -> None:
    """Register `factory` under `name`; `default_checkpoint`: for a factory that takes a `checkpoint`,
    the function giving the path it loads without one (so that a key names those weights)."""
    CONTROLLERS[name] = factory
    if default_checkpoint is not None:
        DEFAULT_CHECKPOINTS[name] = default_checkpoint


def default_checkpoint(name: str):
    """The checkpoint path (a `pathlib.Path`) controller `name` loads when its spec names none; None for
    a controller without a checkpoint or without a default.  `ppuu.checkpoints.CheckpointError` if the
    shipped file is missing."""
    all_controllers()
    fn = DEFAULT_CHECKPOINTS.get(name)
    return None if fn is None else fn()


def all_controllers() -> dict[str, Callable[..., Controller]]:
    """Every registered controller: the baselines here plus those the planner and learned-method
    modules register when imported (imported here, late, because they import this module)."""
    import ppuu.coupled_mpc  # noqa: F401  (cfm-pl, cfm-km-pl, dfm-km-pl, cfm-km-mpc)
    import ppuu.planning  # noqa: F401  (the DFM-KM MPC planners)

    return CONTROLLERS


def make_controller(name: str, **kwargs) -> Controller:
    registry = all_controllers()
    if name not in registry:
        raise KeyError(f"unknown controller {name!r}; available: {', '.join(sorted(registry))}")
    return registry[name](**kwargs)


# -- options ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ConfigField:
    """One configurable field of a controller."""

    kwarg: str
    """The factory's keyword argument that takes the config dataclass."""
    path: tuple[str, ...]
    """Attribute path inside that dataclass (nested configs: ('cost', 'offroad_weight'))."""
    type: type
    """bool, int, float or str."""
    default: object
    """The default value."""
    bounds: Bounds | None = None
    """The allowed range of a number (declared with the field, `ppuu.bounds.bounded`; None: any)."""


def _config_type(param: inspect.Parameter, hints: dict) -> type | None:
    default = param.default
    if dataclasses.is_dataclass(default) and not isinstance(default, type):
        return type(default)
    hint = hints.get(param.name)
    for t in (hint, *typing.get_args(hint)):
        if isinstance(t, type) and dataclasses.is_dataclass(t):
            return t
    return None


def config_kwargs(name: str) -> dict[str, type]:
    """The factory keyword arguments of controller `name` that take config dataclasses -> their types."""
    factory = all_controllers()[name]
    target = factory.__init__ if isinstance(factory, type) else factory
    try:
        hints = typing.get_type_hints(target)
    except Exception:  # unresolvable annotations: fall back to the defaults' types
        hints = {}
    out = {}
    for p in inspect.signature(factory).parameters.values():
        t = _config_type(p, hints)
        if t is not None:
            out[p.name] = t
    return out


def takes_checkpoint(name: str) -> bool:
    """Whether controller `name`'s factory takes a `checkpoint` (path) argument."""
    return "checkpoint" in inspect.signature(all_controllers()[name]).parameters


def _fields_of(cls: type, default, kwarg: str, prefix: tuple) -> list[ConfigField]:
    out = []
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            # One level of nesting (a planner's cost config); deeper configs (the raster geometry the
            # models were built for) are not options.
            if not prefix:
                out += _fields_of(type(value), value, kwarg, prefix + (f.name,))
        elif isinstance(value, bool | int | float | str):
            out.append(ConfigField(kwarg, prefix + (f.name,), type(value), value, f.metadata.get(BOUNDS_KEY)))
    return out


def config_fields(name: str) -> dict[str, ConfigField]:
    """Every option of controller `name` by the name a user writes: the field name where it is unique
    among the controller's configs, else 'kwarg.field' (qualified names always work)."""
    fields: list[ConfigField] = []
    for kwarg, cls in config_kwargs(name).items():
        fields += _fields_of(cls, cls(), kwarg, ())
    out: dict[str, ConfigField] = {}
    short = [f.path[-1] for f in fields]
    for f, s in zip(fields, short, strict=True):
        out[".".join((f.kwarg,) + f.path)] = f
        if short.count(s) == 1:
            out[s] = f
    return out


def coerce(text: str, kind: type, what: str):
    """`text` read as `kind` (bool, int, float, str); floats must be finite.  ValueError naming `what`."""
    if kind is bool:
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"{what}: expected true or false, got {text!r}")
        return text.lower() in ("true", "1")
    try:
        value = kind(text)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: cannot read {text!r} as {kind.__name__}") from None
    if kind is float and not math.isfinite(value):
        raise ValueError(f"{what}: expected a finite number, got {text!r}")
    return value


def configure(name: str, options: dict[str, str]) -> dict[str, object]:
    """Keyword arguments of controller `name`'s factory for 'name=value' overrides: one config dataclass
    per keyword, the defaults with the overrides applied.  ValueError for an unknown option (listing the
    known ones), an unreadable value, or a number outside the field's declared range (`ppuu.bounds`)."""
    if not options:
        return {}
    known = config_fields(name)
    if not known:
        raise ValueError(f"controller {name!r} takes no options (got {', '.join(sorted(options))})")
    values: dict[str, dict[tuple, object]] = {}
    for opt, text in options.items():
        if opt not in known:
            listed = ", ".join(sorted(k for k in known if "." not in k))
            raise ValueError(f"unknown {name} option {opt!r}; options: {listed}")
        f = known[opt]
        value = check(coerce(text, f.type, f"{name} option {opt}"), f.bounds, f"{name} option {opt}")
        values.setdefault(f.kwarg, {})[f.path] = value
    kwargs = {}
    for kwarg, cls in config_kwargs(name).items():
        if kwarg in values:
            try:
                kwargs[kwarg] = _replace_path(cls(), values[kwarg])
            except ValueError as exc:  # a config's own validation (__post_init__)
                raise ValueError(f"{name} options: {exc}") from None
    return kwargs


def _replace_path(obj, values: dict[tuple, object]):
    direct = {p[0]: v for p, v in values.items() if len(p) == 1}
    nested: dict[str, dict[tuple, object]] = {}
    for p, v in values.items():
        if len(p) > 1:
            nested.setdefault(p[0], {})[p[1:]] = v
    for k, sub in nested.items():
        direct[k] = _replace_path(getattr(obj, k), sub)
    return dataclasses.replace(obj, **direct)
