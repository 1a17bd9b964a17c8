"""The one list of controllers: name -> factory, kind, and what a name implies (DESIGN.md §5).

It names the implementations ('module:factory', imported when an entry's factory is first used, so
that the names and kinds cost no torch import) and none of them imports it, so adding a controller is
its own module plus one `Entry` line below (docs/design-notes.md, "Adding a controller").  Everything
that lists or builds controllers by name reads this: the co-simulation's spec validator and factory
(cosim.specs, cosim.controller_factory), the traffic names (cosim.traffic.base), the video's colours
(cosim.video), the table scripts, `scripts/train_policy.py --method` and the policy trainer
(ppuu.train.policy: the forward-model variant each policy learns through).

Kinds: 'baseline' (a rule, no model), 'policy' (a learned policy: `fm_variant` names the forward model
it learns through), 'planner' (MPC), 'expert' (the log's own actions).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ppuu.control.base import Controller, Factory

KINDS = ("baseline", "policy", "planner", "expert")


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

    @property
    def factory(self) -> Factory:
        """Builds it; its keyword arguments are its options (ppuu.control.base.configure)."""
        return _resolve(self.target)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"catalog entry {self.name}: kind {self.kind!r} not one of {', '.join(KINDS)}")
        if (self.kind == "policy") != bool(self.fm_variant):
            raise ValueError(f"catalog entry {self.name}: a policy, and only a policy, names its fm_variant")


def _resolve(target: str):
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def _shipped(method: str) -> Callable[[], Path]:
    def path() -> Path:
        from ppuu.models.policy import shipped_policy

        return shipped_policy(method, 1)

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
    """The catalog entry of `name`; KeyError listing the known names."""
    try:
        return CATALOG[name]
    except KeyError:
        raise KeyError(f"unknown controller {name!r}; available: {', '.join(sorted(CATALOG))}") from None


def factory(name: str) -> Factory:
    return entry(name).factory


def make_controller(name: str, **kwargs) -> Controller:
    return entry(name).factory(**kwargs)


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
