#!/usr/bin/env python3
"""The paper's Table 1 by one command: every ego method x traffic on the test egos, over the policy seeds.

  python scripts/table1.py --out docs/data/table1/records.jsonl --workers 2 \\
      --table docs/data/table1/table1.md --plot docs/table1-failures.png
  python scripts/table1.py --quick --out runs/t1.jsonl          # a minute-scale smoke run
  python scripts/table1.py ... --report                         # the table and plot only, nothing runs

Egos: --episodes per slot from the learning dataset's test split (cosim/data/test-egos.json, as
`evaluate.py --egos test`), on the recordings the dataset was built from.  Ego methods (--methods):
cfm-pl, cfm-km-pl, dfm-km-pl (the shipped policies, seeds s1..s3; dfm-km-pl:logged: trained against the
logged world), dfm-km-mpc (constant-velocity
predictor), dfm-km-mpc:dfm-km (the learned DFM-KM predictor, dfm-km@dfm-km-cpu; dfm-km-mpc:dfm-km-cv: the
learned correction of constant velocity, dfm-km@dfm-km-cv-cpu, beyond the paper), expert (replay only),
idm; cfm-km-mpc only when asked (about 1 s per step).  Traffic (--traffic): replay, sumo, cfm-km-pl,
cfm-pl (every other car driven by the shipped policy; cfm-km-pl:warped: by the warped-log CFM-KM PL),
dfm-km-mpc (every other car planned by DFM-KM MPC, constant-velocity predictor, in one batched
optimisation; dfm-km-mpc-fast: the same, each car re-planning every 5th step, ~4x faster).

Seeds (--seeds 1,2,3) pair as follows: run s uses the ego policy of seed s (METHOD-cpu-sS), the traffic
policy of seed s (cfm-km-pl@cfm-km-pl-cpu-sS) and episode seed s (SUMO's seed, the traffic assignment).
A cell in which nothing depends on the seed (a non-learned ego in replay or in DFM-KM-MPC traffic: both
deterministic) runs once, as seed 1, and reports one seed.  Each record names its ego checkpoint (hash)
and its canonical traffic (METHOD@REF#HASH12), so the policy seeds are part of every episode key.

Scale: --scale NAME=EPISODES[:MAX_STEPS][:sSEED+SEED...] gives a traffic column (NAME = TRAFFIC), an ego
method (METHOD/*) or one cell (METHOD/TRAFFIC) fewer egos per seed (the first EPISODES of the egos taken in
turn from each slot; 0 leaves it out), a step cap (DFM-KM-MPC traffic takes ~1.7 s a step) and fewer
seeds (e.g. dfm-km-mpc-fast=1:30:s1).  A cell capped below 1500
steps (150 s, the default; by --max-steps or --scale) counts collisions and off-road as failures, not
the episodes cut at the cap.
--quick: 1 ego per slot, seed 1, 60 steps, DFM-KM-MPC traffic 1 ego of 20 steps (overrides --episodes,
--seeds, --max-steps and --scale).

Records are appended to --out as they finish; a rerun resumes (runs only what is missing, retries error
records).  The table and plot count only the records of the grid asked for.  Exit status: 0 ok, 1 an
episode failed or a record could not be written, 2 bad input (one line, before anything runs), 130
interrupted (Ctrl-C; 143 SIGTERM of a --workers run: one line, records kept, a rerun resumes).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from cosim.errors import EXIT_BAD_INPUT, EXIT_EPISODE_FAILED, EXIT_OK, InputError, one_line_warnings
from ppuu.control.catalog import CATALOG, names, plugin_entry_points

POLICIES = names("policy")
"""Learned ego methods (the catalog's policies), shipped seeds s1..s3 (ppuu/assets/policy/METHOD-cpu-sS)."""
LEARNED_PREDICTOR = "dfm-km@dfm-km-cpu"
CV_PRIOR_PREDICTOR = "dfm-km@dfm-km-cv-cpu"
"""The learned DFM-KM that corrects constant velocity (ForwardModelConfig.prior; beyond the paper)."""
METHODS = {
    # option name: (table label, controller, predictor)
    **{m: (m, m, "") for m in POLICIES},
    "dfm-km-pl:logged": ("dfm-km-pl (logged world)", "dfm-km-pl", ""),
    "cfm-km-pl:warped": ("cfm-km-pl (warped log)", "cfm-km-pl", ""),
    "cfm-km-mpc": ("cfm-km-mpc", "cfm-km-mpc", ""),
    "dfm-km-mpc": ("dfm-km-mpc (cv)", "dfm-km-mpc", "constant-velocity"),
    "dfm-km-mpc:dfm-km": ("dfm-km-mpc (dfm-km)", "dfm-km-mpc", LEARNED_PREDICTOR),
    "dfm-km-mpc:dfm-km-cv": ("dfm-km-mpc (dfm-km, cv prior)", "dfm-km-mpc", CV_PRIOR_PREDICTOR),
    "expert": ("expert", "expert", ""),
    "idm": ("idm", "idm", ""),
}
"""Ego methods: --methods name -> (label in the table, controller of ppuu.control.catalog, predictor)."""
assert all(c in CATALOG for _, c, _ in METHODS.values()), "a table1 method names no catalog controller"
LEARNED = {**{m: m for m in POLICIES}, "dfm-km-pl:logged": "dfm-km-pl-logged",
           "cfm-km-pl:warped": "cfm-km-pl-warped"}
"""Ego methods with shipped checkpoints per seed: --methods name -> checkpoint stem (ASSETS/STEM-cpu-sS;
dfm-km-pl:logged: DFM-KM PL trained against the logged world, ppuu.train.logged_world; cfm-km-pl:warped:
CFM-KM PL trained through the log's frames warped to its KM pose, ppuu.train.warped_world; not among the
defaults yet, as its rows are not in the committed grid)."""
DEFAULT_METHODS = "cfm-pl,cfm-km-pl,dfm-km-pl,dfm-km-pl:logged,dfm-km-mpc,dfm-km-mpc:dfm-km,expert,idm"
TRAFFIC = ("replay", "sumo", "cfm-km-pl", "cfm-km-pl:warped", "cfm-pl", "dfm-km-mpc", "dfm-km-mpc-fast")
"""Traffic columns, in table order (dfm-km-mpc-fast: each car re-plans every 5th step,
ppuu.control.dfm_km_mpc; cfm-km-pl:warped: every other car driven by the warped-log CFM-KM PL of the
run's seed)."""
DEFAULT_TRAFFIC = "replay,sumo,cfm-km-pl,cfm-pl,dfm-km-mpc"
TRAFFIC_POLICIES = {"cfm-km-pl": ("cfm-km-pl", "cfm-km-pl"), "cfm-pl": ("cfm-pl", "cfm-pl"),
                    "cfm-km-pl:warped": ("cfm-km-pl", "cfm-km-pl-warped")}
"""Policy-driven traffic columns -> (controller, shipped checkpoint stem: ASSETS/STEM-cpu-sS per seed)."""
SEEDED_TRAFFIC = ("sumo", *TRAFFIC_POLICIES)
"""Traffic whose episodes depend on the seed (SUMO's seed, the traffic policy's seed)."""
FULL_STEPS = 1500
"""EpisodeConfig's default max_steps (150 s): an episode that long has not been cut short."""
QUICK = {"episodes": 1, "seeds": "1", "max_steps": 60, "mpc_traffic": "1:20"}


@dataclass(frozen=True)
class Run:
    """One grid point: ego method x traffic x seed x ego."""

    method: str
    """--methods name."""
    traffic: str
    """Traffic column name."""
    seed: int
    slot: str
    vehicle_id: int
    start_frame: int
    max_steps: int
    capped: bool
    """max_steps is below FULL_STEPS (--max-steps or the column's --scale cap): a timeout there is an
    episode cut short, not a failure."""
    protocol: str = "strict"
    """Evaluation protocol (`cosim.runtime.protocols`); a reference protocol's uncapped run has max_steps
    None."""


def method_of(method: str) -> tuple[str, str, str]:
    """(label, controller, predictor) of a --methods name: METHODS', else a plugin's (its 'module:Class'
    or entry-point name, `ppuu.control.catalog.entry`: label and controller as given, no predictor)."""
    return METHODS.get(method, (method, method, ""))


def label_of(method: str, protocol: str = "strict") -> str:
    """The table's method label: the method's, with ' [protocol]' for a protocol other than strict (so
    the protocols of one method stand side by side)."""
    label = method_of(method)[0]
    return label if protocol == "strict" else f"{label} [{protocol}]"


@dataclass(frozen=True)
class Scale:
    """A --scale limit."""

    episodes: int
    """Egos per seed (0: the cell is left out)."""
    max_steps: int | None = None
    seeds: tuple[int, ...] | None = None
    """Only these of --seeds (None: all)."""


def parse_scale(items, methods: list[str], traffic: list[str]) -> dict[str, Scale]:
    """--scale NAME=EPISODES[:MAX_STEPS][:sSEED+SEED...], NAME a traffic column (TRAFFIC), an ego method in
    every traffic (METHOD/*) or one cell (METHOD/TRAFFIC) -> {'METHOD|*/TRAFFIC|*': Scale}."""
    from cosim.runtime import specs

    out = {}
    for item in items:
        name, eq, rest = item.partition("=")
        n, *more = rest.split(":")
        try:
            caps = [int(x) for x in more if x and not x.startswith("s")]
            seeds = [tuple(int(v) for v in x[1:].split("+")) for x in more if x.startswith("s")]
            if len(caps) > 1 or len(seeds) > 1:
                raise ValueError
            value = Scale(int(n), caps[0] if caps else None, seeds[0] if seeds else None)
        except ValueError:
            raise InputError(f"--scale {item!r}: expected NAME=EPISODES[:MAX_STEPS][:sSEED+SEED...]"
                             ) from None
        m, slash, t = name.partition("/")
        if not slash:
            m, t = "*", name
        if not eq or m not in (*METHODS, *methods, "*") or t not in (*TRAFFIC, "*") or m == t == "*":
            raise InputError(f"--scale {item!r}: NAME must be TRAFFIC ({', '.join(TRAFFIC)}), METHOD/* or "
                             f"METHOD/TRAFFIC (methods: {', '.join(METHODS)})")
        if m not in (*methods, "*") or t not in (*traffic, "*"):
            raise InputError(f"--scale {item!r}: {name} is not in --methods / --traffic")
        specs.check_count("--scale episodes", value.episodes, 0)
        if value.max_steps is not None:
            specs.check_count("--scale max steps", value.max_steps)
        out[f"{m}/{t}"] = value
    return out


def grid(methods: list[str], traffic: list[str], seeds: list[int], egos: dict[str, list[tuple[int, int]]],
         max_steps: int, scale: dict[str, Scale], protocols: tuple[str, ...] = ("strict",)) -> list[Run]:
    """Every run of the table, cheap columns first (traffic in TRAFFIC order, then seed, ego, method).

    egos: per slot, (vehicle id, start frame) in list order.  scale: `parse_scale`'s, keys '*/TRAFFIC',
    'METHOD/*', 'METHOD/TRAFFIC'.  A cell limited by it (the smallest limits that apply, the seeds all
    allow) takes the first EPISODES of the egos taken in turn from each slot (slot 1's first, slot 2's
    first, ..., slot 1's second, ...).  A cell in which nothing depends on the seed runs its first seed."""
    interleaved = []
    for i in range(max(map(len, egos.values()), default=0)):
        interleaved += [(slot, *es[i]) for slot, es in egos.items() if i < len(es)]

    def limits(m: str, t: str) -> tuple[int, int, list[int]]:
        applied = [scale[k] for k in (f"*/{t}", f"{m}/*", f"{m}/{t}") if k in scale]
        n = min([len(interleaved), *(a.episodes for a in applied)])
        allowed = [s for s in seeds if all(a.seeds is None or s in a.seeds for a in applied)]
        if m not in LEARNED and t not in SEEDED_TRAFFIC:
            allowed = allowed[:1]  # deterministic: the same episode for every seed
        return n, min([max_steps, *(a.max_steps for a in applied if a.max_steps is not None)]), allowed

    runs = []
    for t in [t for t in TRAFFIC if t in traffic]:
        for seed in seeds:
            for i, (slot, vid, start) in enumerate(interleaved):
                for m in methods:
                    n, steps, allowed = limits(m, t)
                    if i >= n or seed not in allowed:
                        continue
                    if m == "expert" and t != "replay":
                        continue  # the expert needs the log
                    for p in protocols:
                        cap = steps if p == "strict" or steps < FULL_STEPS else None  # theirs: the log's end
                        runs.append(Run(m, t, seed, slot, vid, start, cap, steps < FULL_STEPS, p))
    return runs


def build_tasks(runs: list[Run], data: str | None):
    """(tasks, cell of a key id -> (label, traffic, seed, capped)) of the runs (specs validated once)."""
    from cosim.eval.evaluate import Task
    from cosim.runtime import specs
    from cosim.runtime.episode import EpisodeConfig
    from cosim.runtime.keys import episode_key
    from cosim.runtime.world import get_world
    from ppuu.checkpoint_ref import ASSET_DIRS, paths, shipped

    world = get_world(data)
    cache: dict = {}

    def controller(m: str, seed: int):
        key = (m, seed if m in LEARNED else 0)
        if key not in cache:
            _, name, predictor = method_of(m)
            # The seed's shipped checkpoint by its path (the key holds its weights' hash, not the path);
            # a seed that was not shipped is refused by the validation as a missing file.
            spec = name
            if m in LEARNED:
                spec = f"{name}@{paths(ASSET_DIRS['policy'] / shipped('policy', LEARNED[m], seed))[0]}"
            cache[key] = specs.validate_controller(spec, "", predictor, flag="--methods")
        return cache[key]

    def traffic_spec(t: str, seed: int) -> str:
        key = ("traffic", t, seed if t in TRAFFIC_POLICIES else 0)
        if key not in cache:
            if t in TRAFFIC_POLICIES:
                name, stem = TRAFFIC_POLICIES[t]
                cache[key] = specs.parse_traffic(f"{name}@{shipped('policy', stem, seed)}")
            else:
                cache[key] = specs.parse_traffic(t)
        return cache[key]

    tasks, cells = [], {}
    for r in runs:
        spec = controller(r.method, r.seed)
        key = episode_key(world, r.slot, r.vehicle_id, r.start_frame, spec, traffic_spec(r.traffic, r.seed),
                          seed=r.seed, max_steps=r.max_steps, protocol=r.protocol)
        tasks.append(Task(key, EpisodeConfig(max_steps=r.max_steps), data, spec.factory_options()))
        cap = r.max_steps if r.capped else None
        cells[key.id()] = (label_of(r.method, r.protocol), r.traffic, r.seed, cap)
    return tasks, cells


def fits(r, max_steps: int | None) -> bool:
    """Whether a record is an episode run with at most `max_steps` steps: it ended (not a timeout) within
    them, or timed out exactly there.  The cap is in the episode key (`EpisodeKey.max_steps`), so a
    record found by its key's id has it; this guards the records from before it was
    (`cosim.runtime.results.with_caps` reads them as of a cap they fit) and a reference protocol's uncapped
    run, which must not have timed out."""
    if max_steps is None:  # a reference protocol's uncapped run: the log's end is its only limit
        return r.outcome != "timeout"
    return r.steps <= max_steps and (r.outcome != "timeout" or r.steps == max_steps)


def usable(latest: dict, tasks) -> dict:
    """The records (by key id) of `latest` that are results of `tasks`: not errors, and `fits` their cap."""
    out = {}
    for t in tasks:
        r = latest.get(t.key.id())
        if r is not None and r.outcome != "error" and fits(r, t.config.max_steps):
            out[t.key.id()] = r
    return out


def report(records, cells: dict, methods: list[str], traffic: list[str], protocols=("strict",)):
    """The cell summaries of the grid's records, in table order (methods as given, each in the given
    protocols side by side, then traffic)."""
    from cosim.eval.tables import group, summarise

    groups = group(records, lambda r: cells[r.key_id()][:3] if r.key_id() in cells else None)
    caps = {(c[0], c[1]): c[3] for c in cells.values()}
    out = []
    for m in methods:
        for p in protocols:
            label = label_of(m, p)
            for t in [t for t in TRAFFIC if t in traffic]:
                if (label, t) in groups:
                    out.append(summarise(label, t, groups[(label, t)], caps[(label, t)]))
    return out


def grid_config(cells: dict, summaries, episodes: int, records: int) -> dict:
    """The grid part of TABLE.config.json: per cell (label, traffic, seed, cap) its episode count, the
    grid's size and how many records the table counted."""
    from collections import Counter

    count = Counter(cells.values())
    return {"episodes_in_grid": episodes, "records_counted": records,
            "cells": [{"method": m, "traffic": t, "seed": s, "max_steps_cap": cap, "episodes": count[c]}
                      for c in sorted(count, key=lambda c: (c[0], TRAFFIC.index(c[1]), c[2]))
                      for m, t, s, cap in [c]],
            "table_rows": [{"method": c.method, "traffic": c.traffic, "seeds": list(c.seeds),
                            "episodes": list(c.episodes)} for c in summaries]}


def plot(cells, path: str | Path, title: str = "") -> None:
    """Grouped bars of the failure rate per ego method (groups) and traffic (bars): bar = mean over
    seeds, error bar = the 95 % Wilson interval of the pooled rate (`cosim.eval.intervals`; also at 0 %),
    a 0 % cell a marker on the axis, step-capped cells hatched, the paper's values as black markers
    (replay: mean ± std; learned traffic: its 1-10 % range).  No title unless given: the caveats are the
    caption's (docs/interactive.md)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(c.method for c in cells))
    traffic = [t for t in TRAFFIC if any(c.traffic == t for c in cells)]
    by = {(c.method, c.traffic): c for c in cells}
    width = 0.84 / max(len(traffic), 1)
    colors = plt.get_cmap("tab10").colors
    with plt.rc_context({"font.size": 12}):
        _draw(plt, cells, methods, traffic, by, width, colors, path, title)


def _draw(plt, cells, methods, traffic, by, width, colors, path, title) -> None:
    import numpy as np
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from cosim.eval.tables import PAPER_INTERACTIVE, PAPER_REPLAY

    fig, ax = plt.subplots(figsize=(max(8.0, 1.7 * len(methods) + 2), 5.6))
    paper_lo, paper_hi = (float(v) for v in PAPER_INTERACTIVE.split("-"))
    for j, t in enumerate(traffic):
        color = colors[j % len(colors)]
        for i, m in enumerate(methods):
            c = by.get((m, t))
            if c is None:
                continue
            x, y = i + (j - (len(traffic) - 1) / 2) * width, c.failure.mean
            lo, hi = c.failure_wilson
            ax.bar(x, y, width, color=color, edgecolor="black", linewidth=0.5,
                   hatch="//" if c.capped is not None else None)
            ax.errorbar(x, y, yerr=[[max(y - lo, 0.0)], [max(hi - y, 0.0)]], fmt="none", ecolor="black",
                        elinewidth=1.0, capsize=2.5)
            if y == 0:  # a 0 % bar has no height: mark it on the axis in the bar's colour
                ax.plot(x, 0, marker="o", ms=6, color=color, mec="black", mew=0.6, clip_on=False, zorder=4)
            paper = m.split(" ")[0]
            if paper in PAPER_REPLAY and t == "replay":
                mean, std = (float(v) for v in PAPER_REPLAY[paper].split("±"))
                ax.errorbar(x, mean, yerr=std, fmt="D", ms=7, color="black", mfc="white", mew=1.5,
                            capsize=3, zorder=5)
            elif paper in PAPER_REPLAY and t in ("cfm-km-pl", "cfm-pl"):
                ax.plot([x, x], [paper_lo, paper_hi], color="black", lw=3, solid_capstyle="butt", zorder=5)
    ax.set_xticks(np.arange(len(methods)), methods, rotation=20, ha="right")
    ax.set_ylabel("episode failure rate [%]")
    ax.set_ylim(0, 105)
    ax.set_xlim(-0.6, len(methods) - 0.4)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    handles = [Patch(facecolor=colors[j % len(colors)], edgecolor="black", label=t)
               for j, t in enumerate(traffic)]
    if any(c.capped is not None for c in cells):
        handles.append(Patch(facecolor="white", edgecolor="black", hatch="//", label="step-capped cell"))
    handles += [Line2D([], [], marker="D", ls="none", color="black", mfc="white", mew=1.5, ms=7,
                       label="paper, replay (mean ± std)"),
                Line2D([], [], color="black", lw=3, label=f"paper, learned traffic ({PAPER_INTERACTIVE} %)")]
    ax.legend(handles=handles, title="traffic", fontsize=10, title_fontsize=11, loc="upper left",
              bbox_to_anchor=(1.01, 1.0), frameon=False)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--methods", default=DEFAULT_METHODS, help=f"ego methods, of {', '.join(METHODS)}, or a "
                   "plugin controller module:Class")
    p.add_argument("--traffic", default=DEFAULT_TRAFFIC, help=f"traffic columns, of {', '.join(TRAFFIC)}")
    p.add_argument("--seeds", default="1,2,3", help="policy / episode seeds (shipped: 1,2,3)")
    p.add_argument("--episodes", type=int, default=17, help="test egos per slot")
    p.add_argument("--slots", default=None, help="slots (default: the test-ego list's)")
    p.add_argument("--egos-file", default=None, help="test-ego list (default: cosim/data/test-egos.json)")
    p.add_argument("--data", default=None, help="the list's trajectories directory (default: recordings)")
    p.add_argument("--max-steps", type=int, default=1500, help="controlled steps per episode (strict; the "
                   "reference protocols run to the log's end unless this or --scale caps below 1500)")
    p.add_argument("--protocol", default="strict", help="evaluation protocol(s), comma-separated: strict, "
                   "ppuu, v (cosim.runtime.protocols); each method's rows side by side, labelled "
                   "'method [protocol]'")
    p.add_argument("--scale", action="append", default=[], metavar="NAME=EPISODES[:MAX_STEPS][:sSEEDS]",
                   help="fewer egos per seed and a step cap for a traffic column (TRAFFIC), a method "
                        "(METHOD/*) or a cell (METHOD/TRAFFIC); repeatable")
    p.add_argument("--quick", action="store_true", help="smoke scale (overrides the scale options)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--backend", default=None, choices=["sequential", "process", "ray"])
    p.add_argument("--ray-address", default=None)
    p.add_argument("--out", required=True, help="JSONL records (appended; a rerun resumes)")
    p.add_argument("--table", default=None, help="write the table here (format: --format, else the suffix: "
                   ".csv, .tex for LaTeX, else Markdown) and the run's config beside it, TABLE.config.json")
    p.add_argument("--format", default=None, choices=["md", "csv", "latex"],
                   help="--table's format (default: by its suffix)")
    p.add_argument("--plot", default=None, help="write the PNG plot here")
    p.add_argument("--report", action="store_true", help="only the table and plot from --out's records")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.seeds = QUICK["episodes"], QUICK["seeds"]
        args.max_steps = QUICK["max_steps"]
        args.scale = [f"{t}={QUICK['mpc_traffic']}" for t in ("dfm-km-mpc", "dfm-km-mpc-fast")
                      if t in args.traffic.split(",")]
    return args


def prepare(args):
    """Validate the input; -> (tasks, cells, methods, traffic).  InputError before anything runs."""
    from cosim.learn.egos import test_egos_grid
    from cosim.runtime import specs

    specs.check_count("--episodes", args.episodes)
    specs.check_count("--workers", args.workers)
    specs.check_count("--max-steps", args.max_steps)
    specs.check_out(args.out)
    for flag, path in (("--table", args.table), ("--plot", args.plot)):
        if path:
            specs.check_out(path, flag)
    specs.check_data_dir(args.data)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS and ":" not in m and m not in plugin_entry_points():
            raise InputError(f"--methods {m!r}: unknown; available: {', '.join(METHODS)}, or a plugin "
                             f"module:Class")  # a plugin is imported and checked with the tasks
    traffic = [t.strip() for t in args.traffic.split(",") if t.strip()]
    for t in traffic:
        if t not in TRAFFIC:
            raise InputError(f"--traffic {t!r}: unknown; available: {', '.join(TRAFFIC)}")
    if not methods or not traffic:
        raise InputError("--methods and --traffic must each name at least one")
    try:
        seeds = sorted({int(s) for s in args.seeds.split(",") if s.strip()})
    except ValueError:
        raise InputError(f"--seeds {args.seeds!r}: expected comma-separated integers") from None
    if not seeds or min(seeds) < 1:
        raise InputError(f"--seeds {args.seeds!r}: need seeds >= 1 (shipped policies: 1, 2, 3)")
    scale = parse_scale(args.scale, methods, traffic)
    data, egos = test_egos_grid(args.episodes, args.slots, args.egos_file, args.data)
    args.protocols = tuple(specs.validate_protocols(args.protocol, many=True))
    runs = grid(methods, traffic, seeds, egos, args.max_steps, scale, args.protocols)
    tasks, cells = build_tasks(runs, data)
    return tasks, cells, methods, traffic


def main(argv=None) -> int:
    one_line_warnings()  # data warnings as one line each, like the error: line
    args = parse_args(argv)
    try:
        tasks, cells, methods, traffic = prepare(args)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from cosim.eval.evaluate import latest_results, run_batch
    from cosim.eval.table_writers import format_of, render, write_config, write_table
    from cosim.eval.tables import table

    errors = 0
    # With the tasks' keys: records from before the step cap was in the key are found under them.
    latest = latest_results(args.out, [t.key for t in tasks])
    if not args.report:
        done = usable(latest, tasks)
        todo = [t for t in tasks if t.key.id() not in done]
        print(f"{len(tasks)} episodes in the grid, {len(todo)} to run")
        backend = args.backend or ("process" if args.workers > 1 else "sequential")
        # resume=True although `todo` leaves out what is done: run_batch reads the file again under its
        # lock, so a second run on the same --out waits and then skips what the first one ran.
        results = run_batch(todo, backend=backend, workers=args.workers, out=args.out, resume=True,
                            ray_address=args.ray_address, progress=not args.no_progress)
        errors = sum(r.outcome == "error" for r in results)
        latest.update({r.key_id(): r for r in results})  # appended to --out: the newest record wins
    records = list(usable(latest, tasks).values())
    summaries = report(records, cells, methods, traffic, args.protocols)
    missing = len(tasks) - len(records)
    rows = table(summaries, traffic_columns=True)
    note = f"{missing} of the grid's {len(cells)} episodes have no record yet (or an error record).\n"
    text = render(rows, "md") + (f"\n{note}" if missing else "")
    print(text)
    if args.table:
        fmt = format_of(args.table, args.format)
        out = render(rows, fmt)
        if missing and fmt != "csv":
            out += f"\n{note}" if fmt == "md" else f"% {note}"
        write_table(args.table, out)
        write_config(args.table, args, **grid_config(cells, summaries, len(tasks), len(records)))
    if args.plot and summaries:
        plot(summaries, args.plot)
    if errors:
        print(f"{errors} episodes failed with an error (records in {args.out}; a rerun retries them)",
              file=sys.stderr)
    return EXIT_EPISODE_FAILED if errors else EXIT_OK


if __name__ == "__main__":
    from cosim.cli import guarded

    sys.exit(guarded(main))
