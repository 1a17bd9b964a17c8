"""Builds the controllers an episode names, with what they need from the world (the static map).

Every controller (by its name in `ppuu.control.catalog`) is built the same way
(`ppuu.control.base.configure`): 'name=value' options set fields of the frozen config dataclasses its
factory declares (DFM-KM MPC: any `DfmKmMpcConfig` or `KmCostConfig` field; IDM: any `IdmConfig` or
`LaneKeepingConfig` field; ...), a factory that takes a `static_map` gets the world's, one that takes a
`predictor` gets the key's, and one that takes a `checkpoint` gets the file of the spec's
`ppuu.checkpoint_ref.CheckpointRef` (given or the shipped default), after checking that the file still
holds the weights the key names.  Specs are validated once before any episode runs (`cosim.runtime.specs`);
the errors raised here are `InputError`s for the same reasons, in case a key is built by hand.
"""

from __future__ import annotations

import inspect

from cosim.errors import InputError
from ppuu.checkpoint_ref import CheckpointError, CheckpointRef
from ppuu.control.base import configure, takes_checkpoint
from ppuu.control.catalog import PluginError, entry, make_controller, names


def parse_options(text: str, flag: str = "--options") -> dict[str, str]:
    """'a=1,b=x' -> {'a': '1', 'b': 'x'}; `InputError` for malformed or repeated items."""
    out: dict[str, str] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise InputError(f"{flag} {text!r}: expected name=value, got {item!r}")
        if name in out:
            raise InputError(f"{flag} {text!r}: {name!r} is given twice")
        out[name] = value.strip()
    return out


def controller_kwargs(name: str, world, *, options: str = "", predictor: str = "",
                      checkpoint: str | CheckpointRef | None = "") -> dict:
    """Keyword arguments of controller `name`'s factory: its configs with `options` applied, the world's
    static map, the predictor and the checkpoint path where the factory takes them.  checkpoint: a path,
    or a `CheckpointRef`, whose file must still hold its weights (InputError otherwise: a checkpoint
    retrained after the key was made is not run under that key)."""
    try:
        factory = entry(name).factory  # a catalog name, or a plugin ('module:Class#CODEHASH') imported here
    except (KeyError, PluginError) as exc:
        raise InputError(exc.args[0]) from None
    try:
        kwargs = configure(factory, parse_options(options), name)
    except InputError:
        raise
    except ValueError as exc:
        raise InputError(f"--options: {exc}") from None
    params = inspect.signature(factory).parameters
    if "static_map" in params:
        kwargs["static_map"] = world.static_map
    if predictor and "predictor" not in params:
        raise InputError(f"controller {name!r} takes no predictor (got {predictor!r})")
    if "predictor" in params:
        kwargs["predictor"] = predictor or "constant-velocity"
    if checkpoint:
        path = checkpoint.path if isinstance(checkpoint, CheckpointRef) else checkpoint
        if not takes_checkpoint(factory):
            raise InputError(f"controller {name!r} takes no checkpoint (got {name}@{path})")
        if isinstance(checkpoint, CheckpointRef):
            try:
                path = checkpoint.verify()
            except CheckpointError as exc:
                raise InputError(f"controller {name!r}: {exc}") from None
        kwargs["checkpoint"] = str(path)
    return kwargs


def build_controller(key, world, options: dict | None = None):
    """The controller of `key.controller` with the overrides of `key.options` and `key.predictor`;
    `options`: further factory keyword arguments (`ControllerSpec.factory_options`: {'checkpoint':
    CheckpointRef}, or a path).  A `CheckpointRef` must be the one the key names (its hash in
    `key.checkpoint`): the key and the weights the worker loads are one."""
    extra = dict(options or {})
    checkpoint = extra.pop("checkpoint", "")
    if isinstance(checkpoint, CheckpointRef) and checkpoint.key_hash != getattr(key, "checkpoint", ""):
        raise InputError(f"episode key {key.id()}: checkpoint {key.checkpoint!r} is not the task's "
                         f"{checkpoint.key_hash!r} ({checkpoint.path})")
    kwargs = controller_kwargs(key.controller, world, options=getattr(key, "options", ""),
                               predictor=getattr(key, "predictor", ""), checkpoint=checkpoint)
    kwargs.update(extra)
    try:
        return make_controller(key.controller, **kwargs)
    except ValueError as exc:  # e.g. an unknown predictor
        raise InputError(f"controller {key.controller!r}: {exc}") from None


def build_traffic_controller(spec: str, world):
    """The controller of a traffic spec 'name' or 'name@checkpoint' (default options)."""
    name, _, given = spec.partition("@")
    checkpoint: str | CheckpointRef = given
    # 'REF#HASH' (cosim.runtime.specs.parse_traffic): the same checkpoint, resolved as an ego's is
    if name in names("policy") and given:
        from ppuu.control.policy import policy_ref

        try:
            checkpoint = policy_ref(name, given)
        except CheckpointError as exc:
            raise InputError(f"--traffic {spec!r}: {exc}") from None
    kwargs = controller_kwargs(name, world, checkpoint=checkpoint)
    return make_controller(name, **kwargs)
