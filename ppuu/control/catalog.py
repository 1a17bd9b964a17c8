"""The one list of controllers: name -> factory, kind, and what a name implies (DESIGN.md §5).

It names the implementations ('module:factory', imported when an entry's factory is first used, so
that the names and kinds cost no torch import) and none of them imports it, so adding a controller is
its own module plus one `Entry` line below (docs/design-notes.md, "Adding a controller").  Everything
that lists or builds controllers by name reads this: the co-simulation's spec validator and factory
(cosim.runtime.specs, cosim.runtime.controller_factory), the traffic names (cosim.sim.traffic.base), the
video's colours (cosim.eval.video_captions), the table scripts, `scripts/train_policy.py --method` and the
policy trainer (ppuu.train.policy_config: the forward-model variant each policy learns through).

Kinds: 'baseline' (a rule, no model), 'policy' (a learned policy: `fm_variant` names the forward model
it learns through), 'planner' (MPC), 'expert' (the log's own actions), 'plugin' (a user's controller).

Plugins: a controller outside this list is named by its 'module:attribute' path (`mypkg.brake:Brake`, a
class or factory in any importable module) or by the name of an installed entry point of the group
PLUGIN_GROUP (`[project.entry-points."i80_cosim.controllers"]` `brake = "mypkg.brake:Brake"`; a catalog
name wins over an entry point of the same name).  `entry` resolves either to an Entry of kind 'plugin'
and checks that it can be a controller (a class with `reset` and `act`, or a callable whose result is
checked when built); `canonical` gives the name an episode key holds, 'module:attribute#CODEHASH'
(CODEHASH: the first 16 hex digits of the sha256 of the module's file), so records of edited plugin code
never stand in for the new code's, and a worker that imports other code than the key names fails the
episode instead of recording it under that key (docs/design-notes.md, "Your own controller").
"""

from __future__ import annotations

import hashlib
import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ppuu.control.base import Controller, Factory

KINDS = ("baseline", "policy", "planner", "expert", "plugin")

PLUGIN_GROUP = "i80_cosim.controllers"
"""Entry-point group of controllers installed by other packages (name -> 'module:attribute')."""
HASH_DIGITS = 16
"""Hex digits of the sha256 of a plugin's module file in its canonical name (as in episode keys)."""


@dataclass(frozen=True)
class Entry:
    """One controller of the catalog."""

    name: str
    """What `--controller`, `--traffic` and episode keys call it."""
    target: str
    """'module:attribute' of its factory, imported on first use (`factory`): the names and kinds are read
    without importing torch (a command's --help, its flag checks)."""
    kind: str
    """One of KINDS."""
    fm_variant: str = ""
    """Policies: the forward-model variant it learns through ('cfm', 'cfm-km', 'dfm-km')."""
    default_checkpoint: Callable[[], Path] | None = None
    """For a factory that takes a `checkpoint`: the path it loads without one (a shipped file), so that
    an episode key names those weights."""
    checkpoint_kind: str = ""
    """What its checkpoint is (`ppuu.checkpoint_ref.KINDS`): 'policy' for a policy, 'file' for a plugin
    (any format, hashed only), 'forward-model' for a planner with a default checkpoint; filled from the
    kind where not given."""

    @property
    def factory(self) -> Factory:
        """Builds it; its keyword arguments are its options (ppuu.control.base.configure)."""
        return _resolve(self.target)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"catalog entry {self.name}: kind {self.kind!r} not one of {', '.join(KINDS)}")
        if (self.kind == "policy") != bool(self.fm_variant):
            raise ValueError(f"catalog entry {self.name}: a policy, and only a policy, names its fm_variant")
        if not self.checkpoint_kind:
            kind = {"policy": "policy", "plugin": "file"}.get(self.kind, "forward-model")
            object.__setattr__(self, "checkpoint_kind", kind)  # frozen: filled once, here
        from ppuu.checkpoint_ref import KINDS as CHECKPOINT_KINDS

        if self.checkpoint_kind not in CHECKPOINT_KINDS:
            raise ValueError(f"catalog entry {self.name}: checkpoint_kind {self.checkpoint_kind!r} not one "
                             f"of {', '.join(CHECKPOINT_KINDS)}")


def _resolve(target: str):
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def _shipped(method: str) -> Callable[[], Path]:
    """The default checkpoint of a policy: its shipped seed-1 file (`ppuu.checkpoint_ref.shipped`)."""
    def path() -> Path:
        from ppuu.checkpoint_ref import shipped, shipped_path

        return shipped_path("policy", shipped("policy", method, 1))

    return path


def _cfm_km_mpc_checkpoint() -> Path:
    from ppuu.control import cfm_km_mpc

    return cfm_km_mpc.default_checkpoint()


_BASE, _POLICY = "ppuu.control.baselines", "ppuu.control.policy"
CATALOG: dict[str, Entry] = {e.name: e for e in (
    Entry("expert", f"{_BASE}:ExpertController", "expert"),
    Entry("keep-lane", f"{_BASE}:KeepLaneController", "baseline"),
    Entry("idm", f"{_BASE}:IdmController", "baseline"),
    Entry("cfm-pl", f"{_POLICY}:make_cfm_pl", "policy", "cfm", _shipped("cfm-pl")),
    Entry("cfm-km-pl", f"{_POLICY}:make_cfm_km_pl", "policy", "cfm-km", _shipped("cfm-km-pl")),
    Entry("dfm-km-pl", f"{_POLICY}:make_dfm_km_pl", "policy", "dfm-km", _shipped("dfm-km-pl")),
    Entry("cfm-km-mpc", "ppuu.control.cfm_km_mpc:make_cfm_km_mpc", "planner", "", _cfm_km_mpc_checkpoint),
    Entry("dfm-km-mpc", "ppuu.control.dfm_km_mpc:make_dfm_km_mpc", "planner"),
    Entry("dfm-km-mpc-fast", "ppuu.control.dfm_km_mpc:make_dfm_km_mpc_fast", "planner"),
)}
"""Every controller, by name."""


def names(kind: str | None = None) -> tuple[str, ...]:
    """The controllers' names (of one kind), in catalog order."""
    return tuple(n for n, e in CATALOG.items() if kind is None or e.kind == kind)


def entry(name: str) -> Entry:
    """The entry of `name`: the catalog's, or a plugin's ('module:attribute', optionally with the
    '#CODEHASH' of its canonical name, which must match the module's file; or an entry point's name of
    PLUGIN_GROUP).  KeyError listing the known names for an unknown name; PluginError (one line) for a
    plugin that cannot be imported, lacks the attribute, is no controller or whose code changed."""
    if name in CATALOG:
        return CATALOG[name]
    target = plugin_target(name)
    if target is None:
        known = [*sorted(CATALOG), *sorted(set(plugin_entry_points()) - set(CATALOG))]
        raise KeyError(f"unknown controller {name!r}; available: {', '.join(known)}, or module:Class")
    _load_plugin(target)
    _, _, given = name.partition("#")
    if given:
        now = code_hash(target)
        if now != given:
            raise PluginError(f"plugin {target}: its module's code changed (its file hashes {now}, not "
                              f"{given}); name it without '#{given}' for a new key")
    return Entry(target, target, "plugin")


def factory(name: str) -> Factory:
    return entry(name).factory


def make_controller(name: str, **kwargs) -> Controller:
    e = entry(name)
    controller = e.factory(**kwargs)
    if e.kind == "plugin":
        missing = _missing_methods(controller)
        if missing:
            raise PluginError(f"plugin {e.target}: what it built ({type(controller).__name__}) is not a "
                              f"controller: no {' or '.join(missing)} (ppuu.control.base.Controller)")
    return controller


# -- plugins: controllers outside the catalog -----------------------------------------------------------


class PluginError(ValueError):
    """A plugin controller that cannot be used; the message is one line (the spec's front end adds the
    flag and the spec)."""


_TARGET = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")
"""'module:attribute': a dotted module path, a dotted attribute path."""


def plugin_entry_points() -> dict[str, str]:
    """Installed entry points of PLUGIN_GROUP: name -> 'module:attribute'."""
    from importlib.metadata import entry_points

    return {ep.name: ep.value.replace(" ", "") for ep in entry_points(group=PLUGIN_GROUP)}


def plugin_target(name: str) -> str | None:
    """The 'module:attribute' a plugin name stands for (its path without '#CODEHASH', or the value of an
    entry point of that name); None for a catalog name or a name that is neither."""
    if name in CATALOG:
        return None
    target = name.partition("#")[0].strip()
    if ":" in target:
        if not _TARGET.fullmatch(target):
            raise PluginError(f"plugin {target!r}: expected module:Class (a dotted module path, a colon, "
                              f"an attribute of it)")
        return target
    return plugin_entry_points().get(target)


def _load_plugin(target: str):
    """The attribute `target` names, imported and checked to be a controller class or factory."""
    module_name, _, attr = target.partition(":")
    module = _import(module_name, target)
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise PluginError(f"plugin {target}: module {module_name} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise PluginError(f"plugin {target}: a {type(obj).__name__}, not a controller class or factory")
    if isinstance(obj, type):
        missing = _missing_methods(obj)
        if missing:
            raise PluginError(f"plugin {target}: class {obj.__name__} is not a controller: no "
                              f"{' or '.join(missing)} (ppuu.control.base.Controller: reset(ids), act(obs))")
    return obj


def _import(module_name: str, target: str):
    try:
        return importlib.import_module(module_name)
    except Exception as exc:  # not found, or the module itself fails (a SyntaxError, a missing dependency)
        text = " ".join(str(exc).split())
        hint = "; is its directory on PYTHONPATH?" if isinstance(exc, ModuleNotFoundError) else ""
        raise PluginError(f"plugin {target}: cannot import module {module_name} "
                          f"({type(exc).__name__}: {text}){hint}") from None


def _missing_methods(obj) -> list[str]:
    return [m for m in ("reset", "act") if not callable(getattr(obj, m, None))]


def code_hash(target: str) -> str:
    """The first HASH_DIGITS hex digits of the sha256 of the file of `target`'s module ('' for a module
    without a file).  Only that file: code the module imports from elsewhere is not covered."""
    module = _import(target.partition(":")[0], target)
    path = getattr(module, "__file__", None)
    if not path:
        return ""
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()[:HASH_DIGITS]


def canonical(name: str) -> str:
    """The name an episode key holds: a catalog name as it is; a plugin (path or entry-point name) as
    'module:attribute#CODEHASH' ('module:attribute' where the module has no file).  Checks it (`entry`)."""
    e = entry(name)
    if e.kind != "plugin":
        return name
    digest = code_hash(e.target)
    return f"{e.target}#{digest}" if digest else e.target


def default_checkpoint(name: str):
    """The checkpoint path (a `pathlib.Path`) controller `name` loads when its spec names none; None for
    a controller without a checkpoint or without a default.  `ppuu.checkpoints.CheckpointError` if the
    shipped file is missing."""
    e = CATALOG.get(name)
    fn = None if e is None else e.default_checkpoint
    return None if fn is None else fn()


def fm_variants() -> dict[str, str]:
    """Policy name -> the forward-model variant it learns through."""
    return {n: e.fm_variant for n, e in CATALOG.items() if e.kind == "policy"}
