#!/usr/bin/env python3
"""Batch evaluation: crash-rate tables over many episodes, controllers and traffic modes.

  python scripts/evaluate.py --slots 0400-0415,0500-0515,0515-0530 --episodes 20 \\
      --methods expert,keep-lane,idm,dfm-km-mpc:constant-velocity,dfm-km-mpc:oracle \\
      --traffic replay,sumo --workers 2 --out runs/table.jsonl --table docs/crash-rates.md

Each method is a controller name, optionally with ':predictor' and then ':options' (name=value pairs
joined by '+', e.g. dfm-km-mpc:constant-velocity:offroad_weight=28.8); the oracle and the
expert only run in replay traffic (they need the log).  Records are appended to --out as they finish;
a rerun resumes.  The table (Markdown) groups by controller, predictor and traffic.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cosim.episode import EpisodeConfig  # noqa: E402
from cosim.evaluate import Task, run_batch  # noqa: E402
from cosim.reporting import markdown_table, summary_lines  # noqa: E402
from cosim.results import EpisodeKey, read_results  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--slots", default="0500-0515", help="comma-separated slot names")
    p.add_argument("--data", default=None, help="directory of trajectories-<slot>.txt (default: bundled)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per slot")
    p.add_argument("--methods", default="expert,keep-lane,idm,dfm-km-mpc:constant-velocity")
    p.add_argument("--traffic", default="replay,sumo", help="comma-separated traffic modes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sumo", default="", help="SUMO overrides for every episode, e.g. sublane_resolution=0.8")
    p.add_argument("--max-steps", type=int, default=1500)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--backend", default=None, choices=["sequential", "process", "ray"])
    p.add_argument("--ray-address", default=None)
    p.add_argument("--out", required=True, help="JSONL file of per-episode records (appended, resumable)")
    p.add_argument("--table", default=None, help="write the Markdown crash-rate table here")
    args = p.parse_args(argv)

    from cosim.world import get_world

    world = get_world(args.data)
    tasks = []
    for slot in args.slots.split(","):
        log = world.log(slot)
        for vid in world.pick_vehicles(slot, args.episodes):
            start = int(log.track(vid).frames[0])
            for method in args.methods.split(","):
                controller, _, rest = method.partition(":")
                predictor, _, options = rest.partition(":")
                options = options.replace("+", ",")
                for traffic in args.traffic.split(","):
                    if (controller == "expert" or predictor == "oracle") and traffic != "replay":
                        continue
                    key = EpisodeKey(slot, vid, controller, traffic, args.seed, start, predictor=predictor,
                                     options=options, sumo=args.sumo)
                    tasks.append(Task(key, EpisodeConfig(max_steps=args.max_steps), args.data))
    print(f"{len(tasks)} episodes")
    backend = args.backend or ("process" if args.workers > 1 else "sequential")
    results = run_batch(tasks, backend=backend, workers=args.workers, out=args.out,
                        ray_address=args.ray_address)
    for line in summary_lines(results):
        print(line)
    table = markdown_table(read_results(args.out))
    print(table)
    if args.table:
        Path(args.table).parent.mkdir(parents=True, exist_ok=True)
        Path(args.table).write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
