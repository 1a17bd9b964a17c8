"""Summaries of episode results: rates, means, Markdown tables.

Records of several evaluation protocols (`cosim.runtime.protocols`) are never pooled: the summary has a line
per protocol and the table a `protocol` column (rows of one setting side by side) and `success alt %` (V's
success_rate_alt) as soon as any record is not 'strict'; records of 'strict' alone give the table as
before.  Every rate of the table that decides a comparison (success, collision) has its 95 % Wilson
interval beside it (`cosim.eval.intervals`: the count is what is known); `table` builds it and
`cosim.eval.table_writers.render`, the one table writer, writes it as Markdown, CSV or LaTeX."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import numpy as np

from cosim.eval.intervals import wilson
from cosim.eval.table_writers import Table
from cosim.runtime.results import EpisodeResult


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
        "success_alt": frac(lambda r: r.success_alt_of),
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


def protocols_of(results: Sequence[EpisodeResult]) -> list[str]:
    """The protocols of `results`, in `cosim.runtime.protocols.PROTOCOLS` order."""
    from cosim.runtime.protocols import PROTOCOLS

    present = {r.protocol for r in results}
    return [p for p in PROTOCOLS if p in present] + sorted(present - set(PROTOCOLS))


def summary_lines(results: Sequence[EpisodeResult]) -> list[str]:
    """Two lines of rates; with records of several protocols (or of a reference one), two per protocol,
    each named (V's success_rate_alt beside the success rate)."""
    names = protocols_of(results)
    if names and names != ["strict"]:
        out = []
        for name in names:
            lines = _summary([r for r in results if r.protocol == name])
            alt = rates([r for r in results if r.protocol == name])["success_alt"]
            out += [lines[0].replace("summary:", f"summary [{name}]:", 1) + f" | success_alt {alt:.1f}%",
                    lines[1]]
        return out
    return _summary(results)


def _summary(results: Sequence[EpisodeResult]) -> list[str]:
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


def _wilson_pct(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def table(results: Sequence[EpisodeResult], by=("controller", "predictor", "options", "traffic", "sumo")
          ) -> Table:
    """A crash-rate table grouped by the given result fields (and by protocol, with a `success alt %`
    column, where any record is not of the 'strict' protocol: the protocols side by side); success and
    collision with their 95 % Wilson intervals."""
    several = protocols_of(results) not in ([], ["strict"])
    if several and "protocol" not in by:
        by = (*by, "protocol")
    groups = defaultdict(list)
    for r in results:
        groups[tuple(getattr(r, f) for f in by)].append(r)
    head = [*by, "episodes", "success %", "success 95 % CI", *(["success alt %"] if several else []),
            "collision %", "collision 95 % CI", "ahead / behind / side", "off-road %", "timeout %",
            "distance m", "ms/step"]
    rows = []
    for g in sorted(groups):
        rs = groups[g]
        s = rates(rs)
        n = s["episodes"]
        rows.append(tuple([*(str(v) or "-" for v in g), str(n), f"{s['success']:.1f}",
            _wilson_pct(sum(r.success for r in rs), n), *([f"{s['success_alt']:.1f}"] if several else []),
            f"{s['collision']:.1f}", _wilson_pct(sum(r.outcome == "collision" for r in rs), n),
            f"{s['collision_ahead']:.0f} / {s['collision_behind']:.0f} / {s['collision_side']:.0f}",
            f"{s['off_road']:.1f}", f"{s['timeout']:.1f}", f"{s['distance_m']:.0f}",
            f"{s['ms_per_step']:.1f}"]))
    return Table(tuple(head), tuple(rows), tuple("l" if j < len(by) else "r" for j in range(len(head))))
