#!/usr/bin/env python3
"""Prediction quality of forward models on the val split, against copy-last-frame, constant velocity and
the truth (ppuu.train.quality.quality_table): vehicle-channel MSE per horizon step.

  python scripts/forward_model_quality.py --data /work/data/i80-episodes \\
      --model cfm=ppuu/assets/forward/cfm-cpu --model cfm-km=ppuu/assets/forward/cfm-km-cpu \\
      --model dfm-km=ppuu/assets/forward/dfm-km-cpu --samples 256 --json docs/data/forward-model-quality.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

STEPS = (1, 2, 5, 10, 15, 20, 25, 30)


def markdown(table: dict) -> str:
    lines = []
    for mode in ("actual", "reference"):
        if mode not in table:
            continue
        veh = table[mode]["vehicle_mse"]
        steps = [s for s in STEPS if s <= table["horizon"]]
        where = "logged ego poses" if mode == "actual" else "zero-action reference trajectory"
        lines.append(f"\n**Target frames centred on the {where}**"
                     f" ({table['samples']} val samples, vehicle-channel MSE x 1e3)\n")
        lines.append("| prediction | " + " | ".join(f"t={s}" for s in steps) + " | mean |")
        lines.append("|---|" + "---:|" * (len(steps) + 1))
        for name, per in veh.items():
            cells = [f"{1e3 * per[s - 1]:.2f}" for s in steps] + [f"{1e3 * sum(per) / len(per):.2f}"]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--model", action="append", default=[], help="LABEL=CHECKPOINT (repeatable)")
    p.add_argument("--samples", type=int, default=256)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    import torch

    from cosim.errors import EXIT_BAD_INPUT, InputError
    from ppuu.checkpoints import CheckpointError
    from ppuu.models import load_forward_model
    from ppuu.train.quality import quality_table

    torch.set_num_threads(1)
    try:
        models = {}
        for spec in args.model:
            label, sep, path = spec.partition("=")
            if not sep or not label or not path:
                raise InputError(f"--model {spec!r}: expected LABEL=CHECKPOINT")
            models[label] = load_forward_model(path)
        if not (Path(args.data) / "manifest.json").is_file():
            raise InputError(f"--data {args.data}: no manifest.json")
    except (InputError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    table = quality_table(args.data, models, samples=args.samples, seed=args.seed, horizon=args.horizon)
    table["models"] = {k: v for k, v in (s.split("=", 1) for s in args.model)}
    print(markdown(table))
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
