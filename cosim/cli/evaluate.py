#!/usr/bin/env python3
"""Batch evaluation: crash-rate tables over many episodes, controllers and traffic modes.

  python scripts/evaluate.py --slots 0400-0415,0500-0515,0515-0530 --episodes 20 \\
      --methods expert,keep-lane,idm,dfm-km-mpc:constant-velocity,dfm-km-mpc:oracle \\
      --traffic replay,sumo --workers 2 --out runs/table.jsonl --table docs/crash-rates.md

Each method is a controller name (or a plugin module:Class), optionally with ':predictor' and then
':options' (name=value pairs joined by '+', e.g. dfm-km-mpc:constant-velocity:offroad_weight=28.8,
mypkg.brake:Brake::decel=3); the oracle and the
expert only run in replay traffic (they need the log).  Traffic modes are comma-separated (replay,sumo,idm);
to include mixes, which contain commas themselves, separate the modes with ';'
(--traffic 'replay;replay:0.5,idm:0.5').  Egos: --egos spread (default) takes --episodes vehicles per
slot spread evenly over the slot's log; --egos test takes them from the learning dataset's test split
(cosim/data/test-egos.json, `cosim.learn.egos`: --episodes per slot, spread evenly over the list, on the
15-minute recordings the dataset was built from; --slots defaults to the list's).  Records are appended
to --out as they finish; a rerun resumes (and retries error records).  The table groups by controller,
predictor and traffic, success and collision with 95 % Wilson intervals (Markdown, CSV or LaTeX by
--table's suffix or --format; all-'-' columns left out; TABLE.config.json beside it); --report rebuilds
it from --out's records without running anything.
Exit status: 0 ok, 1 an episode failed or a record could not be written (one line), 2 bad input (one
line, before anything runs), 130 interrupted (Ctrl-C; 143 SIGTERM of a --workers run: one line, records
kept, a rerun resumes).
"""

from __future__ import annotations

import argparse
import sys

from cosim.errors import EXIT_BAD_INPUT, EXIT_EPISODE_FAILED, EXIT_OK, InputError, one_line_warnings


def main(argv=None) -> int:
    one_line_warnings()  # data warnings as one line each, like the error: line
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--slots", default=None, help="comma-separated slot names (default: 0500-0515; with "
                   "--egos test, the list's slots)")
    p.add_argument("--data", default=None, help="directory of trajectories-<slot>.txt (default: bundled)")
    p.add_argument("--episodes", type=int, default=10, help="episodes (egos) per slot")
    p.add_argument("--egos", default="spread", choices=["spread", "test"],
                   help="spread: over the slot's log; test: the dataset's test split (cosim.learn.egos)")
    p.add_argument("--egos-file", default=None, help="test-ego list (default: cosim/data/test-egos.json)")
    p.add_argument("--methods", default="expert,keep-lane,idm,dfm-km-mpc:constant-velocity")
    p.add_argument("--traffic", default="replay,sumo", help="comma-separated traffic modes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sumo", default="", help="SUMO overrides for every episode, e.g. sublane_resolution=0.8")
    p.add_argument("--max-steps", type=int, default=None,
                   help="step cap (default: the protocol's: 1500 for strict, none for ppuu and v)")
    p.add_argument("--protocol", default="strict",
                   help="evaluation protocol(s), comma-separated: strict, ppuu, v "
                        "(cosim.runtime.protocols); the table shows them side by side")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--backend", default=None, choices=["sequential", "process", "ray"])
    p.add_argument("--ray-address", default=None)
    p.add_argument("--out", required=True, help="JSONL file of per-episode records (appended, resumable)")
    p.add_argument("--table", default=None, help="write the crash-rate table here (format: --format, else "
                   "the suffix: .csv, .tex for LaTeX, else Markdown) and the run's config beside it, "
                   "TABLE.config.json")
    p.add_argument("--format", default=None, choices=["md", "csv", "latex"],
                   help="--table's format (default: by its suffix)")
    p.add_argument("--report", action="store_true",
                   help="only the table of every record in --out (nothing is validated or run)")
    args = p.parse_args(argv)
    from cosim.eval.evaluate import latest_results, run_batch
    from cosim.eval.reporting import summary_lines, table
    from cosim.eval.table_writers import format_of, render, write_config, write_table

    results, tasks = [], []
    if not args.report:
        try:
            tasks = prepare(args)
        except InputError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        print(f"{len(tasks)} episodes")
        backend = args.backend or ("process" if args.workers > 1 else "sequential")
        results = run_batch(tasks, backend=backend, workers=args.workers, out=args.out,
                            ray_address=args.ray_address)
        for line in summary_lines(results):
            print(line)
    records = list(latest_results(args.out).values())
    rows = table(records)
    print(render(rows, "md").rstrip("\n"))
    if args.table:
        write_table(args.table, render(rows, format_of(args.table, args.format)))
        write_config(args.table, args, episodes_in_grid=len(tasks) if tasks else None,
                     records_counted=len(records))
    return EXIT_EPISODE_FAILED if any(r.outcome == "error" for r in results) else EXIT_OK


def prepare(args) -> list:
    """Validate every input, then the tasks of the grid (`cosim.eval.evaluate.Task`s; InputError before
    anything runs)."""
    from cosim.eval.evaluate import Task
    from cosim.runtime import specs
    from cosim.runtime.episode import EpisodeConfig
    from cosim.runtime.keys import episode_key
    from cosim.runtime.world import get_world

    specs.check_count("--episodes", args.episodes)
    specs.check_count("--workers", args.workers)
    protocols = specs.validate_protocols(args.protocol, many=True)
    caps = specs.check_max_steps(args.max_steps, protocols)
    specs.check_count("--seed", args.seed, 0)
    specs.validate_sumo(args.sumo)
    specs.check_out(args.out)
    if args.table:
        specs.check_out(args.table, "--table")
    specs.check_data_dir(args.data)
    methods = []
    for method in filter(None, args.methods.split(",")):
        controller, rest = specs.split_method(method)  # a plugin 'module:Class' has a colon of its own
        predictor, _, options = rest.partition(":")
        methods.append(specs.validate_controller(controller, options.replace("+", ","), predictor))
    modes = args.traffic.split(";") if ";" in args.traffic else args.traffic.split(",")
    modes = [specs.parse_traffic(m) for m in modes if m.strip()]
    slots, data, egos = ego_grid(args)
    world = get_world(data)
    tasks = []
    for slot in slots:
        for vid, start in egos(world, slot):
            for spec in methods:
                for traffic in modes:
                    if (spec.name == "expert" or spec.predictor == "oracle") and traffic.text != "replay":
                        continue
                    for protocol in protocols:
                        key = episode_key(world, slot, vid, start, spec, traffic, seed=args.seed,
                                          sumo=args.sumo, protocol=protocol, max_steps=caps[protocol])
                        tasks.append(Task(key, EpisodeConfig(max_steps=caps[protocol]), data,
                                          spec.factory_options()))
    return tasks


def ego_grid(args):
    """(slots, data directory, egos(world, slot) -> [(vehicle id, start frame), ...]) of --egos."""
    from cosim.runtime import specs
    from cosim.runtime.world import get_world

    if args.egos == "test":
        from cosim.learn.egos import test_egos_grid

        data, chosen = test_egos_grid(args.episodes, args.slots, args.egos_file, args.data)
        return list(chosen), data, lambda world, slot: chosen[slot]
    slots = [s for s in (args.slots or "0500-0515").split(",") if s]
    world = get_world(args.data)
    for slot in slots:
        specs.check_slot(world, slot)

    def egos(world, slot):
        log = world.log(slot)
        return [(vid, int(log.track(vid).frames[0])) for vid in world.pick_vehicles(slot, args.episodes)]

    return slots, args.data, egos


if __name__ == "__main__":
    from cosim.cli import guarded

    sys.exit(guarded(main))
