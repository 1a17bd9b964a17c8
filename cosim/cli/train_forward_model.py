#!/usr/bin/env python3
"""Train a forward model (CFM, CFM-KM or DFM-KM) on the learning data (docs/world-models.md).

  python scripts/train_forward_model.py --model dfm-km --preset cpu --data /work/data/i80-episodes \\
      --out runs/dfm-km-cpu --minutes 30
  python scripts/train_forward_model.py --model cfm --preset tiny --synthetic --out /tmp/fm   # smoke run

Deterministic phase, then the latent phase (the preset's schedule, cut by --minutes); Adam, gradient
clipping, a CSV log (log.csv, val.csv), a PNG strip of predicted vs true validation frames, safetensors +
JSON checkpoints.  Run it again with the same arguments to resume after a kill (from the last
validation).  Same seed and arguments: the same run, bit for bit (on the same device and thread count).
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, choices=("cfm", "cfm-km", "dfm-km"))
    p.add_argument("--preset", default="cpu", choices=("tiny", "cpu", "paper"))
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="dataset directory (scripts/make_dataset.py episodes)")
    src.add_argument("--synthetic", action="store_true", help="synthetic scenes instead of data (smoke runs)")
    p.add_argument("--overfit", action="store_true", help="with --synthetic: one fixed batch every step")
    p.add_argument("--out", required=True, help="run directory (checkpoints, logs); resumed if present")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--minutes", type=float, default=None, help="training time budget [min]")
    p.add_argument("--steps", type=int, default=None, help="override the preset's total steps (the "
                   "deterministic/latent split keeps its proportion)")
    p.add_argument("--deterministic-steps", type=int, default=None, help="steps of the deterministic phase "
                   "(the rest of --steps is the latent phase); with --steps, reproduces a --minutes run "
                   "from the steps and latent_start_step its JSON records")
    p.add_argument("--batch-size", type=int, default=None, help="override the preset's batch size")
    p.add_argument("--deterministic-only", action="store_true", help="no latent phase: every step (and all "
                   "of --minutes) deterministic, z = 0, as every consumer evaluates the model")
    p.add_argument("--n-pred", type=int, default=None, help="frames unrolled per training sample (default: "
                   "the preset's); e.g. 30, the horizon DFM-KM MPC and the policies unroll")
    p.add_argument("--prior", default=None, choices=("last", "constant-velocity"), help="what each "
                   "step's prediction corrects (dfm-km): the last frame (default, the paper's) or the "
                   "constant-velocity extrapolation of the other cars (beyond the paper; "
                   "ForwardModelConfig.prior; corrected in logit space)")
    p.add_argument("--vehicle-weight", type=float, default=None, help="weight of the vehicle channel in the "
                   "image loss (default 1: the plain pixel mean)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:N")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads on CPU (default 1)")
    p.add_argument("--no-resume", action="store_true", help="start afresh even if --out holds a run")
    p.add_argument("--init", default=None, metavar="CHECKPOINT", help="start from this forward model (a path "
                   "or a shipped name; same preset, variant and prior): a new leg of a finished run")
    p.add_argument("--stop-after", type=int, default=None, help="end after this many steps of this "
                   "invocation (resumable)")
    p.add_argument("--tensorboard", default=None, metavar="DIR", help="also write log.csv / val.csv as "
                   "TensorBoard scalars into DIR (needs the tensorboard package: the `tb` extra)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)

    import dataclasses

    from cosim.errors import EXIT_BAD_INPUT, InputError
    from cosim.version import code_version
    from ppuu.checkpoints import CheckpointError
    from ppuu.models import model_config, train_config
    from ppuu.train.common import FlagError, TensorBoardLogs, training_device
    from ppuu.train.forward import (
        SyntheticSource,
        open_dataset_source,
        target_frames_for,
        train_forward_model,
    )

    try:
        if args.overfit and not args.synthetic:
            raise InputError("--overfit: only with --synthetic")
        device = training_device(args.device, args.threads, args.minutes)
        tensorboard = TensorBoardLogs(args.out, args.tensorboard)  # fails here if not installed
        mcfg = model_config(args.preset, args.model)
        tcfg = train_config(args.preset)
        if args.prior is not None:
            try:
                # A prior is corrected in logit space, so that a zero correction gives it back.
                residual = "logit" if args.prior != "last" else mcfg.image_residual
                mcfg = dataclasses.replace(mcfg, prior=args.prior, image_residual=residual)
            except ValueError as exc:
                raise InputError(f"--prior: {exc}") from exc
        if args.steps is not None:
            if args.steps < 1:
                raise InputError(f"--steps: must be >= 1, got {args.steps}")
            det = round(args.steps * tcfg.deterministic_steps / max(tcfg.total_steps, 1))
            tcfg = dataclasses.replace(tcfg, deterministic_steps=det, latent_steps=args.steps - det,
                                       val_every=min(tcfg.val_every, args.steps))
        if args.deterministic_steps is not None:
            if not 0 <= args.deterministic_steps <= tcfg.total_steps:
                raise InputError(f"--deterministic-steps: must lie in [0, {tcfg.total_steps}], got "
                                 f"{args.deterministic_steps}")
            tcfg = dataclasses.replace(tcfg, deterministic_steps=args.deterministic_steps,
                                       latent_steps=tcfg.total_steps - args.deterministic_steps)
        if args.batch_size is not None:
            if args.batch_size < 1:
                raise InputError(f"--batch-size: must be >= 1, got {args.batch_size}")
            tcfg = dataclasses.replace(tcfg, batch_size=args.batch_size)
        if args.deterministic_only:
            if args.deterministic_steps is not None:
                raise InputError("--deterministic-only and --deterministic-steps: give one of them")
            tcfg = dataclasses.replace(tcfg, deterministic_steps=tcfg.total_steps, latent_steps=0,
                                       minutes_latent_fraction=0.0)
        if args.n_pred is not None:
            if args.n_pred < 1:
                raise InputError(f"--n-pred: must be >= 1, got {args.n_pred}")
            tcfg = dataclasses.replace(tcfg, n_pred=args.n_pred)
        if args.vehicle_weight is not None:
            if not (args.vehicle_weight > 0 and math.isfinite(args.vehicle_weight)):
                raise InputError(f"--vehicle-weight: must be finite and > 0, got {args.vehicle_weight}")
            tcfg = dataclasses.replace(tcfg, vehicle_weight=args.vehicle_weight)
        frames = target_frames_for(args.model)
        if args.synthetic:
            source = SyntheticSource(args.seed, frames, overfit=args.overfit)
        else:
            source = open_dataset_source(args.data, frames, args.seed)
        from ppuu.models import ForwardModel

        counts = ForwardModel(mcfg, source.normaliser).parameter_counts()
        print(f"{args.model} ({args.preset}): {counts['total'] / 1e6:.3f} M parameters "
              f"({counts['inference'] / 1e6:.3f} M used at inference, the rest is the posterior)")
        given = argv if argv is not None else sys.argv[1:]
        provenance = {"command": "python scripts/train_forward_model.py " + " ".join(map(shlex.quote, given)),
                      "preset": args.preset, "seed": args.seed, "threads": args.threads,
                      "code_version": code_version(), "parameters": counts}
        with tensorboard:
            init = None
            if args.init is not None:
                from ppuu.control.policy import resolve_fm

                try:
                    init = resolve_fm(args.init)
                except CheckpointError as exc:
                    raise InputError(f"--init {args.init}: not a checkpoint path ({exc})") from exc
            res = train_forward_model(mcfg, tcfg, source, args.out, seed=args.seed, minutes=args.minutes,
                                      device=device, resume=not args.no_resume, progress=not args.quiet,
                                      provenance=provenance, stop_after=args.stop_after, init=init)
    except (InputError, CheckpointError, FlagError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    v = res.val
    extra = f", position error {v['position_error_m_mean']:.3f} m" if "position_error_m_mean" in v else ""
    print(f"{args.model} ({args.preset}): {res.steps} steps in {res.seconds / 60:.1f} min"
          f" (latent from step {res.latent_start_step}); val over {v['horizon']} steps: image MSE "
          f"{v['image_mse_mean']:.5f}, vehicle MSE {v['vehicle_mse_mean']:.5f} (copy-last "
          f"{v['copy_last_vehicle_mse_mean']:.5f}){extra} -> {res.model_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
