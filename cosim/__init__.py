"""SUMO co-simulation of NGSIM I-80 (DESIGN.md).  `cosim.run_episode(...)`: one episode from Python
(`cosim.api`).

`import cosim` stays cheap (no torch, no SUMO): `run_episode` is looked up on first use (PEP 562
`__getattr__`), which imports `cosim.api`.
"""

import importlib

__all__ = ["run_episode"]

_LAZY = {"run_episode": "cosim.api"}
"""Attribute -> the module that defines it, imported on first access."""


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
