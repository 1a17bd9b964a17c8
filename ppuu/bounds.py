"""Allowed ranges of config fields, declared once next to each field and checked where options are parsed.

A config dataclass declares a field's range with `bounded` instead of a plain default::

    horizon: int = bounded(30, 2, 200)
    \"\"\"Planning horizon T [steps of dt].\"\"\"
    desired_speed: float = bounded(29.0, 0.0, 60.0, lo_open=True)   # (0, 60]

The range lives in the field's metadata (`dataclasses.field(metadata={"bounds": Bounds(...)})`), so it is
seen by everything that walks the fields; `ppuu.control.base.configure` checks every '--options' value
against it (one error naming the option, the value and the range).  Constructing a config directly in
code is not range-checked here (a test may need a horizon of 1000); each config's own `__post_init__`
still refuses values that cannot work at all.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

KEY = "bounds"
"""The metadata key of a field's `Bounds`."""


@dataclass(frozen=True)
class Bounds:
    """A closed, open or half-open interval of numbers; None for an unbounded side."""

    lo: float | None = None
    """Smallest allowed value (None: no lower bound)."""
    hi: float | None = None
    """Largest allowed value (None: no upper bound)."""
    lo_open: bool = False
    """`lo` itself is excluded (e.g. a speed that is divided by: > 0)."""
    hi_open: bool = False
    """`hi` itself is excluded."""

    def contains(self, value: float) -> bool:
        """Whether `value` (a finite number) is in the interval (NaN never is)."""
        if isinstance(value, float) and math.isnan(value):
            return False
        if self.lo is not None and (value < self.lo or (self.lo_open and value == self.lo)):
            return False
        return not (self.hi is not None and (value > self.hi or (self.hi_open and value == self.hi)))

    def __str__(self) -> str:
        if self.hi is None:
            if self.lo is None:
                return "any number"
            return f"{'>' if self.lo_open else '>='} {self.lo:g}"
        if self.lo is None:
            return f"{'<' if self.hi_open else '<='} {self.hi:g}"
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"


def bounded(default, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
            hi_open: bool = False):
    """A dataclass field with `default` and the allowed range [lo, hi] (open where said)."""
    b = Bounds(lo, hi, lo_open, hi_open)
    if not b.contains(default):
        raise ValueError(f"default {default!r} is outside its own range {b}")
    return dataclasses.field(default=default, metadata={KEY: b})


def check(value, bounds: Bounds | None, what: str):
    """`value` if it is inside `bounds` (None: anything); else ValueError '{what}: VALUE is outside RANGE'."""
    if bounds is not None and not isinstance(value, bool) and not bounds.contains(value):
        raise ValueError(f"{what}: {value!r} is outside the allowed range {bounds}")
    return value
