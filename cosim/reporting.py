"""Summaries of episode results: rates, means, Markdown tables."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import numpy as np

from cosim.results import EpisodeResult


def rates(results: Sequence[EpisodeResult]) -> dict:
    """Success / collision / off-road rates [%] and means over a group of episodes."""
    n = len(results)
    if n == 0:
        return {"episodes": 0}
    frac = lambda pred: 100.0 * sum(1 for r in results if pred(r)) / n  # noqa: E731
    ok = [r for r in results if r.outcome != "error"]
    return {
        "episodes": n,
        "success": frac(lambda r: r.success),
        "collision": frac(lambda r: r.outcome == "collision"),
        "collision_ahead": frac(lambda r: r.collision == "ahead"),
        "collision_behind": frac(lambda r: r.collision == "behind"),
        "collision_side": frac(lambda r: r.collision == "side"),
        "off_road": frac(lambda r: r.off_road),
        "timeout": frac(lambda r: r.outcome in ("timeout", "log_exhausted")),
        "errors": n - len(ok),
        "distance_m": float(np.mean([r.distance_m for r in ok])) if ok else 0.0,
        "mean_speed": float(np.mean([r.mean_speed for r in ok])) if ok else 0.0,
        "ms_per_step": float(np.mean([r.ms_per_step for r in ok])) if ok else 0.0,
    }


def summary_lines(results: Sequence[EpisodeResult]) -> list[str]:
    s = rates(results)
    if not s["episodes"]:
        return ["no episodes"]
    return [
        f"summary: {s['episodes']} episodes | success {s['success']:.1f}% | collision {s['collision']:.1f}% "
        f"(ahead {s['collision_ahead']:.1f}, behind {s['collision_behind']:.1f}, side "
        f"{s['collision_side']:.1f}) | off-road {s['off_road']:.1f}% | timeout/log end {s['timeout']:.1f}%",
        f"         mean distance {s['distance_m']:.1f} m | mean speed {s['mean_speed']:.1f} m/s | "
        f"{s['ms_per_step']:.1f} ms per step | errors {s['errors']}",
    ]


def markdown_table(results: Sequence[EpisodeResult],
                   by=("controller", "predictor", "options", "traffic", "sumo")) -> str:
    """A crash-rate table grouped by the given result fields."""
    groups = defaultdict(list)
    for r in results:
        groups[tuple(getattr(r, f) for f in by)].append(r)
    head = [*by, "episodes", "success %", "collision %", "ahead / behind / side", "off-road %",
            "timeout %", "distance m", "ms/step"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in sorted(groups):
        s = rates(groups[g])
        lines.append("| " + " | ".join([*(str(v) or "-" for v in g), str(s["episodes"]),
            f"{s['success']:.1f}", f"{s['collision']:.1f}",
            f"{s['collision_ahead']:.0f} / {s['collision_behind']:.0f} / {s['collision_side']:.0f}",
            f"{s['off_road']:.1f}", f"{s['timeout']:.1f}", f"{s['distance_m']:.0f}",
            f"{s['ms_per_step']:.1f}"]) + " |")
    return "\n".join(lines)
