"""Builds the controller an episode key names, with what it needs from the world (the static map).

`EpisodeKey.options` carries overrides as 'name=value,...'. For the DFM-KM planner a name is a field
of `KmCostConfig` (offroad_weight, proximity_weight, alpha, ...) or of `DfmKmMpcConfig` (iterations,
lr, horizon, warm_start, ...); values are parsed as the field's type.  Options are part of the key, so
results with different settings never mix.
"""

from __future__ import annotations

import dataclasses

from ppuu.controllers import CONTROLLERS, make_controller

PLANNERS = ("dfm-km-mpc",)


def parse_options(text: str) -> dict[str, str]:
    """'a=1,b=x' -> {'a': '1', 'b': 'x'} with a clear error for malformed items."""
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"controller options: expected name=value, got {item!r}")
        out[name.strip()] = value.strip()
    return out


def _coerce(value: str, current, field: str):
    if isinstance(current, bool):
        if value.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"controller option {field}: expected true or false, got {value!r}")
        return value.lower() in ("true", "1")
    try:
        return type(current)(value)
    except (TypeError, ValueError) as exc:
        kind = type(current).__name__
        raise ValueError(f"controller option {field}: cannot read {value!r} as {kind}") from exc


def mpc_config(options: dict[str, str]):
    """A DfmKmMpcConfig with the given overrides (cost fields and planner fields)."""
    from ppuu.costs import KmCostConfig
    from ppuu.mpc import DfmKmMpcConfig

    base = DfmKmMpcConfig()
    cost_fields = {f.name for f in dataclasses.fields(KmCostConfig)}
    mpc_fields = {f.name for f in dataclasses.fields(DfmKmMpcConfig)} - {"cost"}
    cost_kw, mpc_kw = {}, {}
    for name, value in options.items():
        if name in cost_fields:
            cost_kw[name] = _coerce(value, getattr(base.cost, name), name)
        elif name in mpc_fields and not isinstance(getattr(base, name), tuple):
            mpc_kw[name] = _coerce(value, getattr(base, name), name)
        else:
            raise ValueError(f"unknown dfm-km-mpc option {name!r}; cost options: "
                             f"{', '.join(sorted(cost_fields))}; planner options: "
                             f"{', '.join(sorted(mpc_fields))}")
    return dataclasses.replace(base, cost=dataclasses.replace(base.cost, **cost_kw), **mpc_kw)


def build_controller(key, world, options: dict | None = None):
    """The controller of `key.controller`; planners get the world's static map, `key.predictor` and the
    overrides of `key.options`."""
    import ppuu.planning  # noqa: F401  (registers the planners)

    options = dict(options or {})
    overrides = parse_options(getattr(key, "options", ""))
    if key.controller in PLANNERS:
        if overrides:
            options["config"] = mpc_config(overrides)
        return make_controller(key.controller, static_map=world.static_map,
                               predictor=key.predictor or "constant-velocity", **options)
    if overrides:
        raise ValueError(f"controller {key.controller!r} takes no options (got {key.options!r})")
    if key.controller not in CONTROLLERS:
        raise KeyError(f"unknown controller {key.controller!r}; available: {', '.join(sorted(CONTROLLERS))}")
    return make_controller(key.controller, **options)
