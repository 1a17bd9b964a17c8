"""Issue 19's speed targets as figures of one `bench.py --suite all` run (`assemble_targets`).

Each target reads one figure out of the suites' results (the JSON of `bench.py --suite cosim`, `agents`,
`highway`, and the two figures of `cosim.bench.extras`), compares it with the issue's bound and says
whether it is met.  A figure whose suite did not run (or was skipped, as highway-env is without the
extra) has value None and met None: not measured is not the same as not met.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Target:
    """One row of issue 19's table, evaluated."""

    figure: str
    """What is measured, in words."""
    value: float | None
    """The measured figure [unit]; None: not measured in this run (see `note`)."""
    bound: float
    """The issue's target [unit]."""
    sense: str
    """'<=' (the figure must not exceed the bound) or '>='."""
    unit: str
    met: bool | None
    """value sense bound; None when value is None."""
    source: str
    """Where in the `--suite all` JSON the figure comes from."""
    issue_now: str
    """The issue's figure before the work ("now" column)."""
    note: str = ""
    """Context of the figure; when value is None, why it was not measured (a suite's skip line, ...)."""


@dataclass(frozen=True)
class TargetSpec:
    """How to read and judge one target (`TARGETS`)."""

    figure: str
    bound: float
    sense: str
    unit: str
    source: str
    issue_now: str
    read: Callable[[dict], float | None]
    """suites' results -> the figure, None when its suite is absent or skipped."""
    note: str = ""


def _get(res: dict, *path: str):
    """res[p0][p1]...; None where a level is missing or a suite was skipped."""
    for p in path:
        if not isinstance(res, dict) or p not in res or "skipped" in res:
            return None
        res = res[p]
    return res


def _ratio(num, den) -> float | None:
    return None if num is None or den is None or den == 0 else float(num) / float(den)


def _float(v) -> float | None:
    return None if v is None else float(v)


NOT_IN_BENCH = "not measured by bench.py"
"""`TargetSpec.source` of a row that no suite measures."""

TARGETS: dict[str, TargetSpec] = {
    "policy_over_idm_step": TargetSpec(
        "co-simulation step with ~150 cpu-preset CFM-KM PL cars / the same step with ~150 IDM cars",
        1.25, "<=", "ratio", "agents.cfm_km_pl.ms_per_step / agents.idm.ms_per_step", "1.7-1.9",
        lambda r: _ratio(_get(r, "agents", "cfm_km_pl", "ms_per_step"),
                         _get(r, "agents", "idm", "ms_per_step"))),
    "policy_act_ms": TargetSpec(
        "of that step: the policy's warm act at ~150 cars", 8.0, "<=", "ms",
        "agents.cfm_km_pl.ms_parts.traffic_act", "18-20",
        lambda r: _float(_get(r, "agents", "cfm_km_pl", "ms_parts", "traffic_act")),
        "agents.cfm_km_pl.mean_agents gives the cars"),
    "replay_over_floor": TargetSpec(
        "full replay step / its SUMO API floor (one ego)", 1.2, "<=", "ratio",
        "cosim.ratio_cosim_replay_to_floor", "1.50-1.66",
        lambda r: _float(_get(r, "cosim", "ratio_cosim_replay_to_floor"))),
    "learning_data_build": TargetSpec(
        "learning-data build (make_dataset.py episodes, 3 slots)", 240.0, "<=", "s", NOT_IN_BENCH,
        "20 min idle, ~2 h under load", lambda r: None,
        "minutes to hours of rendering: run make_dataset.py episodes; also <= 4 GB on disk"),
    "split_s": TargetSpec(
        "recomputing the train/val/test ego split (cosim.learn.egos.recomputed_split, no split cache, the "
        "three slots' logs loaded)", 10.0, "<=", "s", "split.recompute_s", "~150 idle, 300+ under load",
        lambda r: _float(_get(r, "split", "recompute_s")),
        "split.load_logs_s: reading the three logs first (split_egos' first call pays both)"),
    "dfm_over_cfm_km_mpc": TargetSpec(
        "DFM-KM MPC step / CFM-KM MPC step, the same learned forward model, the paper's schedule", 0.05, "<=",
        "ratio", "mpc.ratio", "0.078 (the paper: 0.44)", lambda r: _float(_get(r, "mpc", "ratio"))),
    "cosim_over_highway_env_per_vehicle": TargetSpec(
        "co-simulation agent-steps/s / highway-env 1.12 highway-v0 (10/10 Hz, Kinematics), same run", 25.0,
        ">=", "ratio", "highway.ratio_per_vehicle", "~20",
        lambda r: _float(_get(r, "highway", "ratio_per_vehicle"))),
}
"""Issue 19's table, one entry per row."""


def evaluate(spec: TargetSpec, results: dict) -> Target:
    """The target `spec` on the suites' `results`."""
    value = spec.read(results)
    if value is None:
        met = None
    elif spec.sense == "<=":
        met = value <= spec.bound
    elif spec.sense == ">=":
        met = value >= spec.bound
    else:
        raise ValueError(f"sense {spec.sense!r}: '<=' or '>='")
    note = spec.note
    if value is None and spec.source != NOT_IN_BENCH:
        entry = results.get(spec.source.split(".", 1)[0])
        if isinstance(entry, dict) and "skipped" in entry:  # e.g. highway-env not installed
            note = entry["skipped"]
        else:
            note = f"no {spec.source} in this run"
    return Target(spec.figure, value, spec.bound, spec.sense, spec.unit, met, spec.source, spec.issue_now,
                  note)


def assemble_targets(results: dict) -> dict[str, dict]:
    """{target key: `Target` as a dict} for every row of `TARGETS`, read from `results` ({"cosim": ...,
    "agents": ..., "highway": ... or {"skipped": line}, "split": ..., "mpc": ...})."""
    return {k: asdict(evaluate(spec, results)) for k, spec in TARGETS.items()}


def summary_lines(targets: dict[str, dict]) -> list[str]:
    """One line per target: key, value, bound, met / not met / not measured."""
    out = []
    for k, t in targets.items():
        if t["value"] is None:
            out.append(f"{k}: not measured ({t['note']})" if t["note"] else f"{k}: not measured")
            continue
        verdict = "met" if t["met"] else "NOT met"
        out.append(f"{k}: {t['value']:.3g} {t['unit']} (target {t['sense']} {t['bound']:g}): {verdict}")
    return out
