"""What an episode video says in words and colours: who drives each car (`controller_kind`, the colour
class of an `EpisodeTrace.labels` entry, read from the controller catalog's kinds; `CONTROLLER_COLOURS`,
`KIND_NAMES`), the title of an episode (`episode_heading`; no hashes in the headline, the checkpoints' go
to the small print) and its outcome (`outcome_banner`, `OUTCOME_COLOURS`).  `cosim.eval.video_frames`
draws them.
"""

from __future__ import annotations

import re
from pathlib import Path

from cosim.runtime.episode import LOG_CONTEXT

CONTROLLER_COLOURS: dict[str, tuple[int, int, int]] = {
    "ego": (255, 127, 14),
    "policy": (148, 52, 210),
    "policy-log": (214, 180, 240),
    "planner": (23, 166, 160),
    "controller": (150, 150, 30),
    "replay": (140, 140, 156),  # not a neutral grey: anti-aliased text is
    "sumo": (31, 100, 220),
    "other": (0, 0, 0),
}
"""RGB of each kind of driver (`controller_kind`)."""

CATALOG_KINDS = {"policy": "policy", "planner": "planner", "baseline": "controller", "expert": "controller",
                 "plugin": "controller"}
"""The colour class of each kind of `ppuu.control.catalog` entry (every one of its KINDS)."""

KIND_NAMES = {
    "ego": "ego", "policy": "learned policy", "policy-log": "learned, on its log (first 2 s)",
    "planner": "MPC planner", "controller": "controller", "replay": "replayed (the log)",
    "sumo": "SUMO-driven", "other": "unknown",
}
"""Legend text of each kind (the kinds that name controllers add their names)."""

OUTCOME_COLOURS = {"success": (44, 160, 44), "collision": (214, 39, 40), "off_road": (160, 40, 120),
                   "timeout": (230, 160, 0), "log_exhausted": (110, 110, 110), "error": (0, 0, 0)}
"""Colour of the banner of each outcome (`cosim.runtime.results.OUTCOMES`)."""


def controller_kind(label: str) -> str:
    """The colour class of an `EpisodeTrace.labels` entry: 'replay', 'sumo', 'policy' (a learned
    policy, 'METHOD@CHECKPOINT#HASH'), 'policy-log' (one still on its log), 'planner' (MPC), 'controller'
    (any other controller) or 'other' ('?': not known), from the entry's kind in ppuu.control.catalog
    (`CATALOG_KINDS`)."""
    from ppuu.control.catalog import CATALOG

    if label in ("replay", "sumo"):
        return label
    if not label or label == "?":
        return "other"
    base = label.removesuffix(LOG_CONTEXT)
    name = base.partition("@")[0].partition("=")[0]
    kind = CATALOG_KINDS.get(CATALOG[name].kind, "controller") if name in CATALOG else "controller"
    return "policy-log" if kind == "policy" and base != label else kind


def _short(label: str) -> str:
    """'cfm-km-pl@cfm-km-pl-cpu-s1#ab12...' -> 'cfm-km-pl@cfm-km-pl-cpu-s1' (the record keeps the hash)."""
    base = label.removesuffix(LOG_CONTEXT).partition("#")[0]
    name, at, ckpt = base.partition("@")
    return name + at + Path(ckpt).name.removesuffix(".safetensors") if at else name


def _traffic_text(traffic: str) -> str:
    """'replay:0.2,sumo:0.2,cfm-km-pl@x#ab:0.6' -> 'replay 20 %, sumo 20 %, cfm-km-pl 60 %'."""
    parts = []
    for item in filter(None, traffic.split(",")):
        m = re.fullmatch(r"(.+?)(?::([0-9.]+))?", item.strip())
        name = _short(m.group(1)).partition("@")[0]
        parts.append(({"replay": "replayed", "sumo": "SUMO"}.get(name, name), float(m.group(2)) if m.group(2)
                      else None))
    total = sum(s for _, s in parts if s is not None)
    if len(parts) < 2 or total <= 0 or any(s is None for _, s in parts):
        return ", ".join(n for n, _ in parts)
    return ", ".join(f"{n} {100 * s / total:.0f} %" for n, s in parts)


def episode_heading(key, title: str = "") -> tuple[str, str, str]:
    """(headline, details, small print) of an episode's `EpisodeKey` (or `EpisodeResult`): who drives
    the ego among what traffic; slot, ego vehicle, seed, protocol and any predictor or options; the
    checkpoint hashes the title leaves out (the record holds them, and the code version).  title: a
    headline of its own (the details then name the controller and the traffic)."""
    traffic = _traffic_text(key.traffic)
    controller = key.controller + (f" ({key.predictor} predictor)" if key.predictor else "")
    headline = title or f"ego {key.controller}, vehicle {key.vehicle_id} | traffic {traffic}"
    details = [f"controller {controller}"] if title else [f"predictor {key.predictor}"] * bool(key.predictor)
    details += [f"traffic {traffic}"] * bool(title and key.traffic != "scenario")  # a scenario's title says
    details += [f"slot {key.slot}", f"ego vehicle {key.vehicle_id}", f"seed {key.seed}",
                f"protocol {key.protocol}"]
    details += [f"options {key.options}"] * bool(key.options) + [f"SUMO {key.sumo}"] * bool(key.sumo)
    hashes = [f"ego weights #{key.checkpoint[:12]}"] * bool(key.checkpoint)
    hashes += [f"{_short(t)}#{t.partition('#')[2].partition(':')[0]}" for t in key.traffic.split(",")
               if "#" in t]
    return headline, " \u00b7 ".join(details), "  ".join(hashes)


def outcome_banner(result) -> tuple[str, tuple[int, int, int]]:
    """(text, colour) of an `EpisodeResult`'s outcome: what the last frame says."""
    o = result.outcome
    run = f"{result.distance_m:.0f} m in {result.time_s:.1f} s of control"
    if o == "success":
        text = f"SUCCESS: {run}"
    elif o == "collision":
        where = f" ({result.collision})" if result.collision else ""
        who = f" with vehicle {result.collision_with}" if result.collision_with else ""
        text = f"COLLISION{where}{who} after {run}"
    elif o == "off_road":
        text = f"OFF-ROAD after {run}"
    elif o == "timeout":
        text = f"TIMEOUT (the step limit): no collision, on the road, {run}"
    elif o == "log_exhausted":
        text = f"LOG ENDED: {run}"
    else:
        text = f"{o.upper().replace('_', ' ')}: {result.error or run}"[:90]
    return text, OUTCOME_COLOURS.get(o, OUTCOME_COLOURS["error"])
