#!/usr/bin/env python3
"""Collect one DAgger round (cosim.learn.dagger): a planner labels the states a policy drives into.

  i80-cosim dagger --out runs/dagger --round 0 --episodes 30                  # the teacher drives (beta 1)
  i80-cosim train-policy --method cfm-km-pl --fm cfm-km-cpu --preset cpu --dagger runs/dagger \\
      --data DATASET --imitation-steps 3000 --steps 3000 --init cfm-km-pl-cpu-s1 --out runs/dagger/p0
  i80-cosim dagger --out runs/dagger --round 1 --beta 0 --student runs/dagger/p0/model

The teacher is DFM-KM MPC with the constant-velocity predictor and the off-road weight --offroad-weight
(default 28.8, ten times the planner's own); the egos are the learning data's train split.  A killed
round resumes with the same command: finished episodes are kept.  Exit 2 with one line on bad input.
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    """The command's flags, their defaults `DaggerConfig`'s."""
    from cosim.learn.dagger import DaggerConfig  # torch-free: --help stays fast

    d = DaggerConfig()  # the defaults, declared once there
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="directory of the rounds (round-K/ per round)")
    p.add_argument("--round", type=int, default=d.round)
    p.add_argument("--beta", type=float, default=d.beta,
                   help="per-episode probability that the teacher drives (default %(default)s)")
    p.add_argument("--student", default=d.student,
                   help="the student policy checkpoint (needed when beta < 1)")
    p.add_argument("--method", default=d.method, help="the student's method (default %(default)s)")
    p.add_argument("--offroad-weight", type=float, default=d.offroad_weight,
                   help="the teacher's C^km off-road weight (default %(default)s)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="train-split egos (default %(default)s)")
    p.add_argument("--max-steps", type=int, default=d.max_steps)
    p.add_argument("--traffic", default=d.traffic)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    from cosim.errors import EXIT_BAD_INPUT, InputError
    from cosim.learn.dagger import DaggerConfig, collect_round

    try:
        import torch

        torch.set_num_threads(1)
        config = DaggerConfig(round=args.round, beta=args.beta, student=args.student, method=args.method,
                              offroad_weight=args.offroad_weight, episodes=args.episodes,
                              max_steps=args.max_steps, traffic=args.traffic, seed=args.seed)
        records = collect_round(config, args.out, progress=not args.quiet)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    outcomes: dict[str, int] = {}
    for r in records:
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
    steps = sum(r.steps for r in records)
    print(f"dagger round {args.round}: {len(records)} episodes, {steps} labelled steps; "
          + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
