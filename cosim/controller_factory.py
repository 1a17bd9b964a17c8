"""Builds the controller an episode key names, with what it needs from the world (the static map)."""

from __future__ import annotations

from ppuu.controllers import CONTROLLERS, make_controller

PLANNERS = ("dfm-km-mpc",)


def build_controller(key, world, options: dict | None = None):
    """The controller of `key.controller`; planners get the world's static map and `key.predictor`."""
    import ppuu.planning  # noqa: F401  (registers the planners)

    options = dict(options or {})
    if key.controller in PLANNERS:
        return make_controller(key.controller, static_map=world.static_map,
                               predictor=key.predictor or "constant-velocity", **options)
    if key.controller not in CONTROLLERS:
        raise KeyError(f"unknown controller {key.controller!r}; available: {', '.join(sorted(CONTROLLERS))}")
    return make_controller(key.controller, **options)
