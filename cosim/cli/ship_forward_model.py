#!/usr/bin/env python3
"""Ship a trained forward model as package data, with the metric a test reproduces without the dataset.

  python scripts/ship_forward_model.py --run /work/runs/D/dfm-km-cpu --name dfm-km-cpu

Copies RUN/model.safetensors to ppuu/assets/forward/NAME.safetensors and writes NAME.json with the run's
provenance (command, seed, training time, val metrics) plus the model's metrics on the fixed val batch
(--batch, a small .npz in the repository), which tests/ppuu/test_models_shipped.py recomputes.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
"""The checkout (this command ships into its ppuu/assets; --batch is relative to it)."""

DEFAULT_BATCH = "tests/ppuu/data/forward-val-batch.npz"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="training run directory (holds model.safetensors)")
    p.add_argument("--name", required=True, help="shipped name, e.g. dfm-km-cpu")
    p.add_argument("--batch", default=DEFAULT_BATCH,
                   help="fixed val batch (.npz), relative to the repository")
    args = p.parse_args(argv)

    import torch

    from cosim.errors import EXIT_BAD_INPUT, InputError
    from ppuu.checkpoints import CheckpointError, read_meta
    from ppuu.models import ASSETS, load_forward_model, save_forward_model
    from ppuu.train.quality import fixed_batch_metrics, priors_path

    torch.set_num_threads(1)
    try:
        batch = ROOT / args.batch
        if not batch.is_file():
            raise InputError(f"--batch {args.batch}: not a file")
        if not args.name or "/" in args.name:
            raise InputError(f"--name {args.name!r}: a plain file name")
        model = load_forward_model(Path(args.run) / "model")
        meta = read_meta(Path(args.run) / "model")
        if model.config.uses_priors and not priors_path(batch).is_file():
            raise InputError(f"--batch {args.batch}: a model with prior {model.config.prior!r} needs its "
                             f"constant-velocity frames, {priors_path(batch).name} (ppuu.train.quality."
                             f"write_fixed_priors)")
    except (InputError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    metrics = fixed_batch_metrics(model, batch)
    provenance = dict(meta["provenance"])
    digest = hashlib.sha256(batch.read_bytes()).hexdigest()
    provenance["shipped_batch"] = {"file": args.batch, "sha256": digest, "metrics": metrics}
    if model.config.uses_priors:
        pp = priors_path(batch)
        provenance["shipped_batch"]["priors_sha256"] = hashlib.sha256(pp.read_bytes()).hexdigest()
    path = save_forward_model(ASSETS / args.name, model, provenance=provenance)
    cv = (f", constant velocity {metrics['prior_vehicle_mse_mean']:.6f}"
          if "prior_vehicle_mse_mean" in metrics else "")
    print(f"{path}: fixed-batch vehicle MSE {metrics['vehicle_mse_mean']:.6f} (copy-last "
          f"{metrics['copy_last_vehicle_mse_mean']:.6f}{cv}) over {metrics['horizon']} steps, "
          f"{metrics['samples']} samples")
    return 0


if __name__ == "__main__":
    sys.exit(main())
