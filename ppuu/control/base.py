"""The controller interface (DESIGN.md §5) and the 'name=value' options engine.

A controller is batched: `reset(ids)`, then `act(obs) -> (n, 2)` actions (a0 [m/s^2], a1 [rad/s]) as in
ppuu.kinematics.  The same interface drives the ego and controller-driven traffic: one `act` per step
for all n agents a controller drives, whose ids are `obs.ids`.  Agents enter and leave between steps, so
any per-agent state (a planner's warm-start plan, a policy's memory) is keyed by agent id, never by row:
`reset(ids)` announces agents that start now, and state under ids that no longer appear in `obs.ids`
may be dropped.  What a controller needs of the observation beyond rasters and states it declares in
its `requirements` (`Requirements`).

Options: a controller factory declares what can be configured by taking frozen config dataclasses as
keyword arguments (`IdmController(idm=IdmConfig(), lane=LaneKeepingConfig())`); `config_fields` lists
their fields (nested dataclasses included) and `configure` turns 'name=value' overrides into those
keyword arguments, with one clear error for an unknown name or an unreadable value.  A factory that
takes a `checkpoint` argument accepts `name@path` specs.  Every function here takes the factory
itself (ppuu.control.catalog maps names to factories), so this module imports no controller.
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
from ppuu.bounds import Bounds, check
from ppuu.observation import Observation


@dataclass(frozen=True)
class Requirements:
    """What a controller needs of the observation beyond the rasters and states of its agents."""

    horizon: int = 0
    """Steps of the future its plan covers [frames of 0.1 s] (0: it does not plan ahead); the oracle
    future it is handed covers this many steps."""
    needs_log: bool = False
    """It drives from the log (the expert): an agent it drives leaves when its log ends."""
    needs_oracle: bool = False
    """It reads the log's future of the other vehicles (`obs.oracle_future`): replay traffic only."""


NO_REQUIREMENTS = Requirements()


class Controller(Protocol):
    name: str

    def reset(self, ids: Sequence) -> None:
        """Agents `ids` start now (they entered, or a new episode began): forget any state held under
        these ids.  Leaving agents are not announced; state under ids absent from `obs.ids` may go."""

    def act(self, obs: Observation) -> np.ndarray:
        """(n, 2) actions for the n agents of `obs` (row i is agent obs.ids[i])."""

    requirements: Requirements
    """What it needs of the observation (`requirements_of` reads it)."""


def requirements_of(controller) -> Requirements:
    """`controller.requirements`; a controller that declares none needs nothing beyond rasters and
    states (`NO_REQUIREMENTS`: test doubles, wrappers of such controllers)."""
    return getattr(controller, "requirements", NO_REQUIREMENTS)


Factory = Callable[..., Controller]
"""What builds a controller: a class or a function taking its options as keyword arguments."""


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


def config_kwargs(factory: Factory) -> dict[str, type]:
    """The keyword arguments of `factory` that take config dataclasses -> their types."""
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


def takes_checkpoint(factory: Factory) -> bool:
    """Whether `factory` takes a `checkpoint` (path) argument."""
    return "checkpoint" in inspect.signature(factory).parameters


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


def config_fields(factory: Factory) -> dict[str, ConfigField]:
    """Every option of `factory` by the name a user writes: the field name where it is unique among the
    controller's configs, else 'kwarg.field' (qualified names always work)."""
    fields: list[ConfigField] = []
    for kwarg, cls in config_kwargs(factory).items():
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


def configure(factory: Factory, options: dict[str, str], name: str) -> dict[str, object]:
    """Keyword arguments of `factory` for 'name=value' overrides: one config dataclass per keyword, the
    defaults with the overrides applied; `name` (the controller's) labels the errors.  ValueError for an
    unknown option (listing the known ones), an unreadable value, or a number outside the field's
    declared range (`ppuu.bounds`)."""
    if not options:
        return {}
    known = config_fields(factory)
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
    for kwarg, cls in config_kwargs(factory).items():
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
