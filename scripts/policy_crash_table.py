#!/usr/bin/env python3
"""Crash-rate rows of the learned policies, mean +- std over their seeds, beside the paper's numbers.

  python scripts/evaluate.py --slots 0400-0415,0500-0515,0515-0530 --episodes 17 \\
      --methods cfm-pl@ppuu/assets/policy/cfm-pl-cpu-s1.safetensors,... --traffic replay,sumo \\
      --out runs/policies.jsonl
  python scripts/policy_crash_table.py runs/policies.jsonl --table docs/data/policy-crash-rates.md

evaluate.py's own table groups episodes by controller name, so the three seeds of a method would be
pooled; here the records are split by their checkpoint hash (cosim.specs.file_hash of the file), one
failure rate per seed, then the mean and (sample) standard deviation over the seeds per method and
traffic.  Failure = any outcome but success (collision, off-road, timeout / end of log), the paper's
"episode failure rate".
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PAPER_REPLAY = {"cfm-pl": "25.2 ± 3.0", "cfm-km-pl": "15.1 ± 1.9", "cfm-km-mpc": "25.4 ± 1.4",
                "dfm-km-mpc": "13.2 ± 1.2"}
"""The paper's Table 1 failure rates [%] in replay traffic (3 seeds)."""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("records", nargs="+", help="JSONL files of evaluate.py / run_cosim.py")
    p.add_argument("--policies", default=None, help="directory of METHOD-cpu-sSEED checkpoints (default: "
                   "ppuu/assets/policy)")
    p.add_argument("--table", default=None, help="write the Markdown table here")
    args = p.parse_args(argv)

    from cosim.results import read_results
    from cosim.specs import file_hash
    from ppuu.models.policy import ASSETS

    pdir = Path(args.policies) if args.policies else ASSETS
    seed_of = {}
    for f in sorted(pdir.glob("*-cpu-s*.safetensors")):
        method, _, seed = f.stem.rpartition("-cpu-s")
        seed_of[(method, file_hash(f))] = int(seed)
    groups: dict[tuple, dict[int, list]] = defaultdict(lambda: defaultdict(list))
    for path in args.records:
        for r in read_results(path):
            seed = seed_of.get((r.controller, r.checkpoint))
            if seed is not None:
                groups[(r.controller, r.traffic)][seed].append(r)
    lines = ["| method | traffic | seeds | episodes per seed | failure % (mean ± std over seeds) | "
             "collision % | off-road % | timeout % | paper, replay failure % |",
             "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for (method, traffic), seeds in sorted(groups.items()):
        def rate(pred, seeds=seeds):
            vals = [100.0 * sum(pred(r) for r in rs) / len(rs) for rs in seeds.values()]
            sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
            return f"{statistics.mean(vals):.1f} ± {sd:.1f}"

        n = sorted({len(rs) for rs in seeds.values()})
        lines.append(f"| {method} | {traffic} | {len(seeds)} | {'/'.join(map(str, n))} | "
                     f"{rate(lambda r: not r.success)} | {rate(lambda r: r.outcome == 'collision')} | "
                     f"{rate(lambda r: r.outcome == 'off_road')} | "
                     f"{rate(lambda r: r.outcome in ('timeout', 'log_exhausted'))} | "
                     f"{PAPER_REPLAY.get(method, '-') if traffic == 'replay' else '-'} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.table:
        Path(args.table).parent.mkdir(parents=True, exist_ok=True)
        Path(args.table).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
