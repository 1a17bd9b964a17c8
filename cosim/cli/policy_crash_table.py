#!/usr/bin/env python3
"""Crash-rate rows of the learned policies, mean +- std over their seeds, beside the paper's numbers.

  python scripts/evaluate.py --slots 0400-0415,0500-0515,0515-0530 --episodes 17 \\
      --methods cfm-pl@ppuu/assets/policy/cfm-pl-cpu-s1.safetensors,... --traffic replay,sumo \\
      --out runs/policies.jsonl
  python scripts/policy_crash_table.py runs/policies.jsonl --table docs/data/policy-crash-rates.md

evaluate.py's own table groups episodes by controller name, so the three seeds of a method would be
pooled; here the records are split by their checkpoint hash (`ppuu.checkpoint_ref`, the key's), one
failure rate per seed, then the mean and (sample) standard deviation over the seeds per method and
traffic (cosim.eval.tables, shared with scripts/table1.py).  Failure = any outcome but success (collision,
off-road, timeout / end of log), the paper's "episode failure rate".
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("records", nargs="+", help="JSONL files of evaluate.py / run_cosim.py")
    p.add_argument("--policies", default=None, help="directory of METHOD-cpu-sSEED checkpoints (default: "
                   "ppuu/assets/policy)")
    p.add_argument("--table", default=None, help="write the table here (format: --format, else the suffix: "
                   ".csv, .tex for LaTeX, else Markdown) and the run's config beside it, TABLE.config.json")
    p.add_argument("--format", default=None, choices=["md", "csv", "latex"],
                   help="--table's format (default: by its suffix)")
    args = p.parse_args(argv)

    from cosim.eval.table_writers import format_of, render, write_config, write_table
    from cosim.eval.tables import group, summarise, table
    from cosim.runtime.results import read_results
    from ppuu.checkpoint_ref import ASSET_DIRS, resolve, shipped, shipped_seed

    pdir = Path(args.policies) if args.policies else ASSET_DIRS["policy"]
    seed_of = {}
    for f in sorted(pdir.glob("*.safetensors")):
        named = shipped_seed(f.stem)  # METHOD-cpu-sSEED; other files (the check batch) are no policy
        if named is not None:
            seed_of[(named[0], resolve("policy", str(f)).key_hash)] = named[1]

    def cell(r):
        seed = seed_of.get((r.controller, r.checkpoint))
        return None if seed is None else (r.controller, r.traffic, seed)

    records = [r for path in args.records for r in read_results(path)]
    groups = group(records, cell)
    cells = [summarise(m, t, seeds) for (m, t), seeds in sorted(groups.items())]
    rows = table(cells)
    print(render(rows, "md"))
    if args.table:
        write_table(args.table, render(rows, format_of(args.table, args.format)))
        seeds = {shipped("policy", m, s): h for (m, h), s in sorted(seed_of.items())}
        write_config(args.table, args, checkpoints=seeds,
                     cells=[{"method": c.method, "traffic": c.traffic, "seeds": list(c.seeds),
                             "episodes": list(c.episodes)} for c in cells])
    return 0


if __name__ == "__main__":
    sys.exit(main())
