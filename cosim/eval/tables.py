"""Failure-rate tables over policy seeds: episodes grouped by (method, traffic, seed), per-seed rates,
mean and sample standard deviation over the seeds (the paper's Table 1 format).

Shared by `scripts/policy_crash_table.py` (seeds from the checkpoint hash) and `scripts/table1.py`
(seeds from the grid).  Failure = any outcome but success (collision, off-road, timeout or end of log),
the paper's "episode failure rate"; a cell run with a step cap shorter than an episode (`capped`) counts
only collisions and off-road as failures, since an episode cut at the cap has not failed.

Every cell carries two 95 % intervals of its failure rate (`cosim.eval.intervals`): a percentile bootstrap of
the mean over seeds, stratified (episodes resampled within each seed, fixed RNG seed), and Wilson's on
the pooled count (failures of all the cell's episodes over their number).  `table` builds the rows and
`cosim.eval.table_writers.render` writes them as Markdown, CSV or LaTeX, all-'-' columns dropped.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

from cosim.eval.intervals import bootstrap_mean_over_seeds, wilson
from cosim.eval.table_writers import Table
from cosim.runtime.results import EpisodeResult

PAPER_REPLAY = {"cfm-pl": "25.2 ± 3.0", "cfm-km-pl": "15.1 ± 1.9", "cfm-km-mpc": "25.4 ± 1.4",
                "dfm-km-mpc": "13.2 ± 1.2"}
"""The paper's Table 1 failure rates [%] in replay traffic (3 seeds)."""
PAPER_INTERACTIVE = "1-10"
"""The paper's failure rates [%] in interactive traffic (CFM PL / CFM-KM PL driving the other cars):
between 1 and 10 % for the methods it lists."""

TIMEOUTS = ("timeout", "log_exhausted")

SeedGroups = dict[tuple[str, str], dict[int, list[EpisodeResult]]]
"""(method, traffic) -> seed -> that seed's episode records."""


@dataclass(frozen=True)
class SeedStat:
    """A quantity over seeds: the mean and sample standard deviation (0 for one seed) of its per-seed
    values."""

    mean: float
    std: float
    seeds: int

    def __str__(self) -> str:
        return f"{self.mean:.1f} ± {self.std:.1f}"


def over_seeds(by_seed: Mapping[int, Sequence[EpisodeResult]], value: Callable[[EpisodeResult], float],
               scale: float = 1.0) -> SeedStat:
    """`value` averaged over each seed's episodes (times `scale`: 100 for a percentage of a predicate),
    then its mean and sample std over the seeds."""
    vals = [scale * sum(float(value(r)) for r in rs) / len(rs) for rs in by_seed.values() if rs]
    if not vals:
        raise ValueError("no episodes")
    return SeedStat(statistics.mean(vals), statistics.stdev(vals) if len(vals) > 1 else 0.0, len(vals))


@dataclass(frozen=True)
class CellSummary:
    """One (method, traffic) cell of a failure table."""

    method: str
    traffic: str
    seeds: tuple[int, ...]
    episodes: tuple[int, ...]
    """Episodes per seed (in seed order)."""
    failure: SeedStat
    """[%] of episodes."""
    collision: SeedStat
    off_road: SeedStat
    timeout: SeedStat
    """[%] timeouts and ends of the log (at a step cap: episodes cut there, not failures)."""
    traffic_collisions: SeedStat
    """Crashes of controller-driven traffic per episode."""
    traffic_off_road: SeedStat
    """Controller-driven traffic vehicles that left the road, per episode."""
    capped: int | None = None
    """The step cap of a cell whose episodes were cut short (None: full episodes)."""
    failures: int = 0
    """Failed episodes of all seeds (pooled; of sum(episodes))."""
    failure_bootstrap: tuple[float, float] = (0.0, 0.0)
    """[%] 95 % stratified percentile-bootstrap interval of failure.mean (`cosim.eval.intervals`)."""
    failure_wilson: tuple[float, float] = (0.0, 0.0)
    """[%] 95 % Wilson interval of the pooled failure rate failures / sum(episodes)."""


def is_failure(r: EpisodeResult, capped: bool = False) -> bool:
    """Failure of an episode: not a success; at a step cap only a collision or off-road."""
    return r.outcome in ("collision", "off_road") if capped else not r.success


def summarise(method: str, traffic: str, by_seed: Mapping[int, Sequence[EpisodeResult]],
              capped: int | None = None) -> CellSummary:
    """The summary of one cell from its records per seed (seeds with no records are dropped)."""
    by_seed = {s: list(rs) for s, rs in sorted(by_seed.items()) if rs}
    pct = 100.0
    failed = [[float(is_failure(r, capped is not None)) for r in rs] for rs in by_seed.values()]
    k, n = int(sum(map(sum, failed))), sum(map(len, failed))
    return CellSummary(
        method, traffic, tuple(by_seed), tuple(len(rs) for rs in by_seed.values()),
        failure=over_seeds(by_seed, lambda r: is_failure(r, capped is not None), pct),
        collision=over_seeds(by_seed, lambda r: r.outcome == "collision", pct),
        off_road=over_seeds(by_seed, lambda r: r.outcome == "off_road", pct),
        timeout=over_seeds(by_seed, lambda r: r.outcome in TIMEOUTS, pct),
        traffic_collisions=over_seeds(by_seed, lambda r: r.traffic_collisions),
        traffic_off_road=over_seeds(by_seed, lambda r: r.traffic_off_road),
        capped=capped, failures=k,
        failure_bootstrap=tuple(pct * v for v in bootstrap_mean_over_seeds(failed)) if n else (0.0, 0.0),
        failure_wilson=tuple(pct * v for v in wilson(k, n)) if n else (0.0, 0.0))


def group(records: Iterable[EpisodeResult], cell_of: Callable[[EpisodeResult], tuple[str, str, int] | None]
          ) -> SeedGroups:
    """Records by (method, traffic) and seed, as `cell_of(record)` -> (method, traffic, seed) names them
    (None: the record belongs to no cell).  Error records are left out (a crash of the code, not an
    outcome)."""
    groups: SeedGroups = defaultdict(lambda: defaultdict(list))
    for r in records:
        if r.outcome == "error":
            continue
        cell = cell_of(r)
        if cell is not None:
            method, traffic, seed = cell
            groups[(method, traffic)][seed].append(r)
    return groups


def paper_value(method: str, traffic: str) -> str:
    """The paper's failure rate of a cell, '-' where it has none (method: the controller name, optionally
    followed by ' ' and a variant, e.g. 'dfm-km-mpc (dfm-km)')."""
    method = method.split(" ")[0]
    if method not in PAPER_REPLAY:
        return "-"
    if traffic == "replay":
        return PAPER_REPLAY[method]
    if traffic in ("cfm-km-pl", "cfm-pl"):
        return f"{PAPER_INTERACTIVE} (range)"
    return "-"


def _interval(lo_hi: tuple[float, float]) -> str:
    return f"[{lo_hi[0]:.1f}, {lo_hi[1]:.1f}]"


def table(cells: Sequence[CellSummary], traffic_columns: bool = False) -> Table:
    """The failure table of `cells` (in the given order).  traffic_columns: add the traffic crashes and
    traffic off-road per episode, the step cap and the paper's value in every traffic (else: the paper's
    replay value only, the policy crash table's format)."""
    head = ["method", "traffic", "seeds", "episodes per seed", *(["steps"] if traffic_columns else []),
            "failure % (mean ± std over seeds)", "95 % CI (bootstrap over seeds)", "failures / episodes",
            "95 % CI (Wilson, pooled)", "collision %", "off-road %", "timeout %",
            *(["traffic crashes / episode", "traffic off-road / episode", "paper failure %"]
              if traffic_columns else ["paper, replay failure %"])]
    rows = []
    for c in cells:
        n = "/".join(map(str, sorted(set(c.episodes))))
        row = [c.method, c.traffic, str(len(c.seeds)), n]
        if traffic_columns:
            row.append(f"≤ {c.capped}" if c.capped is not None else "full")
        row += [str(c.failure), _interval(c.failure_bootstrap), f"{c.failures} / {sum(c.episodes)}",
                _interval(c.failure_wilson), str(c.collision), str(c.off_road), str(c.timeout)]
        if traffic_columns:
            row += [f"{c.traffic_collisions.mean:.2f} ± {c.traffic_collisions.std:.2f}",
                    f"{c.traffic_off_road.mean:.2f} ± {c.traffic_off_road.std:.2f}",
                    paper_value(c.method, c.traffic)]
        else:
            row.append(PAPER_REPLAY.get(c.method, "-") if c.traffic == "replay" else "-")
        rows.append(tuple(row))
    align = tuple("l" if h in ("method", "traffic") or h.startswith("paper") else "r" for h in head)
    return Table(tuple(head), tuple(rows), align)
