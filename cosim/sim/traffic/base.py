"""Traffic providers: each owns a set of non-ego vehicles and moves them every step (DESIGN.md §5).

The episode asks every provider in turn, twice per step:

* `place(frame)` before `simulationStep`: add the vehicles that enter at this frame, move or command the
  ones it drives, remove the ones that leave;
* `observe()` after it: the states of its vehicles as they are now (`VehicleStates`).

Vehicles enter where and when the log has them, whatever drives them afterwards; which provider owns a
vehicle is decided per vehicle (`TrafficMix`), so replayed, SUMO-driven and controller-driven traffic
(`cosim.sim.traffic.controlled`: any registered controller, later learned policies) can share one road.
"""

from __future__ import annotations

import importlib
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cosim.errors import InputError
from cosim.sim.sumo import SumoSession, VehicleStates

PROVIDERS = {"replay": "cosim.sim.traffic.replay:ReplayProvider",
             "sumo": "cosim.sim.traffic.sumo_driven:SumoProvider"}
"""Traffic that no controller drives, by name: the log (replay) and SUMO's own models.  The one
registration of a provider: name -> 'module:Class', imported when an episode uses it (so this module
imports none of the providers, which import it).  The order is a mix's canonical order (`mix_order`)."""


def provider_class(name: str) -> type:
    """The class registered as provider `name` in `PROVIDERS` (its `for_episode` makes one)."""
    module, _, attr = PROVIDERS[name].partition(":")
    return getattr(importlib.import_module(module), attr)

MAIN_ROUTE = ("up", "main1", "aux", "main2", "down")
RAMP_ROUTE = ("ramp", "aux", "main2", "down")
RAMP_GORE_X = 140.0
"""x [m] where the ramp joins the auxiliary lane; a vehicle logged in lane 7 before it is on the ramp."""

VCLASS_TYPES = {1: "moto", 2: "car", 3: "truck"}

SHARE_PATTERN = re.compile(r"\+?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?", re.ASCII)
"""A traffic share as a user writes it: ASCII digits with an optional point and exponent ('1', '0.25',
'.5', '2e-1').  Python's float() also reads '1_0' (= 10), 'inf', 'nan', ' 1 ' and non-ASCII digits; those
are refused."""


class TrafficProvider(Protocol):
    """What the episode needs from a traffic provider."""

    name: str

    @classmethod
    def for_episode(cls, session: SumoSession, log, vehicle_ids, keep_route: int) -> TrafficProvider:
        """The provider of an episode's `vehicle_ids` (`log`: its `LogIndex`; `keep_route`: the episode's
        moveToXY mode for vehicles placed at their logged x, y every step)."""

    def place(self, frame: int) -> None:
        """Add, move and remove this provider's vehicles for `frame` (before the simulation step)."""

    def observe(self) -> VehicleStates:
        """States of this provider's vehicles after the step."""

    def close(self) -> None:
        """Forget the vehicles (the session is closing)."""


def install_routes_and_types(session: SumoSession) -> None:
    """Routes for mainline and ramp entries and one vType per NGSIM class (idempotent per session)."""
    sim = session.sim
    if "main" in sim.route.getIDList():
        return
    sim.route.add("main", list(MAIN_ROUTE))
    sim.route.add("ramp", list(RAMP_ROUTE))
    for cls, name in VCLASS_TYPES.items():
        sim.vehicletype.copy("DEFAULT_VEHTYPE", name)
        sim.vehicletype.setVehicleClass(name, {1: "motorcycle", 2: "passenger", 3: "truck"}[cls])
        if cls == 3:
            sim.vehicletype.setAccel(name, 1.3)
            sim.vehicletype.setDecel(name, 4.0)
    sim.vehicletype.copy("DEFAULT_VEHTYPE", "ego")


def route_for(x: float, lane: int) -> str:
    """Route of a vehicle first seen at x [m] in NGSIM lane `lane`."""
    return "ramp" if lane == 7 and x < RAMP_GORE_X else "main"


def mix_order(item: tuple[str, float]) -> tuple[int, str]:
    """Sort key of a mix's (name, share) items: the providers in `PROVIDERS` order (replay, sumo), then
    controllers by name."""
    name = item[0]
    order = list(PROVIDERS)
    return (order.index(name) if name in PROVIDERS else len(order), name)


@dataclass(frozen=True)
class TrafficMix:
    """Which provider drives each logged vehicle.

    `fractions` maps provider names to shares; each vehicle is assigned by a hash of (seed, vehicle id), so
    the assignment is stable under changes of the episode list and identical across processes.
    """

    fractions: tuple[tuple[str, float], ...] = (("replay", 1.0),)
    """(provider name, share) pairs; shares are normalised.  A name is 'replay', 'sumo' or a controller
    spec ('idm', 'name@checkpoint')."""
    seed: int = 0
    """Seed of the per-vehicle assignment."""

    @staticmethod
    def parse(text: str, seed: int = 0) -> TrafficMix:
        """Grammar `NAME[:SHARE],...`: NAME is replay, sumo or a controller name (optionally
        name@checkpoint); SHARE a non-negative decimal number (default 1; `SHARE_PATTERN`: no '1_0',
        'inf', 'nan'); shares are normalised.  One clear `InputError` for anything else."""
        from ppuu.control.catalog import CATALOG as CONTROLLERS  # baselines, planners, policies

        parts: list[tuple[str, float]] = []
        for item in text.split(","):
            item = item.strip()
            name, share = item, 1.0
            head, sep, tail = item.rpartition(":")
            if sep:
                try:
                    share = float(tail)
                except ValueError:
                    raise InputError(f"--traffic {text!r}: share {tail!r} of {head!r} is not a "
                                     f"number") from None
                name = head.strip()
                if not math.isfinite(share) or share < 0:
                    raise InputError(f"--traffic {text!r}: share of {name!r} must be a finite number >= 0, "
                                     f"got {tail!r}")
                if not SHARE_PATTERN.fullmatch(tail.strip()):
                    raise InputError(f"--traffic {text!r}: share {tail!r} of {name!r}: write a plain decimal "
                                     f"number (digits, an optional point and exponent, e.g. 0.5)")
            base = name.partition("@")[0]
            if not name or (base not in PROVIDERS and base not in CONTROLLERS):
                raise InputError(f"--traffic {text!r}: unknown traffic {name!r} (expected "
                                 f"{', '.join(PROVIDERS)} or a controller: {', '.join(sorted(CONTROLLERS))})")
            if name in (n for n, _ in parts):
                raise InputError(f"--traffic {text!r}: {name!r} is listed twice")
            parts.append((name, share))
        total = sum(s for _, s in parts)
        if total <= 0:
            raise InputError(f"--traffic {text!r}: shares must add up to a positive number")
        # Canonical order: the assignment cuts [0, 1) into the items' shares in this order, so
        # 'sumo:0.5,replay:0.5' and 'replay:0.5,sumo:0.5' give every car the same driver (and one key).
        parts.sort(key=mix_order)
        return TrafficMix(tuple((n, s / total) for n, s in parts), seed)

    @property
    def names(self) -> tuple[str, ...]:
        """The providers with a positive share."""
        return tuple(n for n, s in self.fractions if s > 0)

    def assign(self, vehicle_ids: Sequence[int]) -> dict[int, str]:
        out = {}
        edges = np.cumsum([s for _, s in self.fractions])
        for vid in vehicle_ids:
            # A small integer hash (splitmix-like), stable across processes unlike hash().
            h = (int(vid) * 0x9E3779B97F4A7C15 + self.seed * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
            h ^= h >> 31
            u = (h % 1_000_003) / 1_000_003
            k = int(np.searchsorted(edges, u, side="right"))
            out[int(vid)] = self.fractions[min(k, len(self.fractions) - 1)][0]
        return out
