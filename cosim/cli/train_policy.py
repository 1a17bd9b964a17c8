#!/usr/bin/env python3
"""Learn a driving policy through a frozen forward model (docs/policies.md): CFM PL, CFM-KM PL, DFM-KM PL.

  python scripts/train_policy.py --method cfm-km-pl --fm cfm-km-cpu --preset cpu --seed 1 \\
      --data /work/data/i80-episodes --out runs/cfm-km-pl-s1 --minutes 6
  python scripts/train_policy.py --method dfm-km-pl --fm /tmp/fm/model --preset tiny --synthetic --out /tmp/p

--fm is a checkpoint path or the name of a shipped forward model (ppuu/assets/forward/NAME); its variant
must be the method's (cfm / cfm-km / dfm-km).  Adam with the preset's schedule (lr / 10 after 70 % of the
steps or of --minutes), tqdm, CSV logs (log.csv, val.csv: the val-split cost), safetensors + JSON
checkpoints (model.* at the end, with the command, seed, time, forward model and val metrics).  Run it
again with the same arguments to resume after a kill.  Same seed and arguments: the same run, bit for
bit (same device and thread count).  With --check-batch FILE the final policy's cost on that fixed batch
is recorded too (the shipped checkpoints' reproducibility check).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    """The command's flags (a function of its own, so a test can read its defaults)."""
    from ppuu.control.catalog import names

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", required=True, choices=names("policy"))
    p.add_argument("--fm", required=True, help="forward-model checkpoint path, or a shipped model's name")
    p.add_argument("--preset", default="cpu", choices=("tiny", "cpu", "paper"))
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="dataset directory (scripts/make_dataset.py episodes)")
    src.add_argument("--synthetic", action="store_true", help="synthetic scenes instead of data (smoke runs)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, logs); resumed if present")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--minutes", type=float, default=None, help="training time budget [min]")
    p.add_argument("--steps", type=int, default=None, help="override the preset's steps")
    p.add_argument("--val-every", type=int, default=None, help="override the preset's validation interval")
    p.add_argument("--imitation-steps", type=int, default=None,
                   help="behaviour-cloning steps before MPUR (override the preset's; 0: none, as PPUU)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:N")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads on CPU (default 1)")
    p.add_argument("--no-resume", action="store_true", help="start afresh even if --out holds a run")
    p.add_argument("--stop-after", type=int, default=None, help="end after this many steps of this "
                   "invocation (resumable)")
    p.add_argument("--check-batch", default=None, help="a check batch (ppuu.control.policy.save_check_batch) "
                   "on which the final policy's cost is recorded in model.json")
    p.add_argument("--closed-loop", type=int, default=0, metavar="EPISODES",
                   help="closed-loop validation: drive this many val-split egos in the co-simulation "
                   "(replay traffic) at every --closed-loop-every steps and at the end (0: off)")
    p.add_argument("--closed-loop-every", type=int, default=200, metavar="STEPS",
                   help="training steps between closed-loop validations (a multiple of the validation "
                   "interval; 0: only at the end)")
    p.add_argument("--closed-loop-steps", type=int, default=300, help="step cap of those episodes")
    p.add_argument("--closed-loop-protocol", default="strict", help="evaluation protocol of those episodes "
                   "(strict, ppuu, v; cosim.runtime.protocols)")
    p.add_argument("--closed-loop-shadow", action="store_true", help="also measure the policy's action "
                   "error along the expert's own drive of the same egos (shadow_accel_bias, ...)")
    p.add_argument("--world", default="model",
                   choices=("model", "logged", "warped-dfm-km", "warped-logged"),
                   help="what the policy unrolls through: its frozen forward model (model); dfm-km-pl: the "
                   "log's other cars rendered at its own poses (logged; ppuu.train.logged_world); cfm-km-pl: "
                   "the DFM-KM's (--fm a dfm-km model) or the log's reference-pose frames resampled to its "
                   "KM pose (warped-dfm-km, warped-logged; ppuu.train.warped_world; beyond the paper)")
    p.add_argument("--anchor-weight", type=float, default=None,
                   help="weight of the behaviour-cloning anchor on the first action kept in the MPUR loss")
    p.add_argument("--km-offroad-weight", type=float, default=None,
                   help="C^km off-road weight of dfm-km-pl (default the DFM-KM MPC's 2.88)")
    p.add_argument("--n-pred", type=int, default=None, help="override the preset's unroll length T")
    p.add_argument("--batch-size", type=int, default=None, help="override the preset's batch size")
    p.add_argument("--lr", type=float, default=None, help="override the preset's learning rate")
    p.add_argument("--max-drift", type=float, default=None,
                   help="only training windows whose states stay within this many metres of the log "
                   "(default: 0.5 with --world logged or warped-logged, all otherwise; <= 0: all)")
    p.add_argument("--sampling", default=None, choices=("episode", "window"),
                   help="training windows drawn per episode (PPUU) or uniformly over all windows, so long "
                   "jam episodes weigh by their frames (default: window with --world logged or "
                   "warped-logged, episode otherwise)")
    p.add_argument("--dagger", default=None, metavar="DIR",
                   help="clone the teacher's labels of the DAgger rounds in DIR (`i80-cosim dagger`) instead "
                   "of the log's actions; imitation steps only (--imitation-steps = --steps); --data gives "
                   "the validation batch")
    p.add_argument("--init", default=None, help="start a fresh run from this policy checkpoint (a path, or "
                   "a shipped name such as cfm-km-pl-cpu-s1) instead of random weights")
    p.add_argument("--tensorboard", default=None, metavar="DIR", help="also write log.csv / val.csv as "
                   "TensorBoard scalars into DIR (needs the tensorboard package: the `tb` extra)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)

    import dataclasses
    import json

    import torch

    from cosim.errors import EXIT_BAD_INPUT, InputError
    from cosim.version import code_version
    from ppuu import checkpoints
    from ppuu.checkpoints import CheckpointError
    from ppuu.control.policy import load_check_batch, policy_path, resolve_fm
    from ppuu.models import load_forward_model
    from ppuu.models.policy import policy_config
    from ppuu.train.common import FlagError, TensorBoardLogs, training_device
    from ppuu.train.forward import SyntheticSource, open_dataset_source
    from ppuu.train.policy import check_metrics, train_policy
    from ppuu.train.policy_config import LOGGED_WORLDS, check_world, train_config, world_fm_variant

    try:
        device = training_device(args.device, args.threads, args.minutes)
        tensorboard = TensorBoardLogs(args.out, args.tensorboard)  # fails here if not installed
        try:
            check_world(args.method, args.world)
        except ValueError as exc:
            raise InputError(f"--world {args.world}: {exc}") from None
        fm_path = resolve_fm(args.fm)
        fm = load_forward_model(fm_path, device=device)
        want = world_fm_variant(args.method, args.world)
        if fm.config.variant != want:
            where = "" if args.world == "model" else f" with --world {args.world}"
            raise InputError(f"--fm {args.fm}: {args.method} needs a {want} forward model{where}, this one "
                             f"is {fm.config.variant}")
        pcfg = policy_config(args.preset)
        tcfg = train_config(args.preset)
        for flag, name in (("steps", "steps"), ("val_every", "val_every")):
            value = getattr(args, flag)
            if value is not None:
                if value < 1:
                    raise InputError(f"--{flag.replace('_', '-')}: must be >= 1, got {value}")
                tcfg = dataclasses.replace(tcfg, **{name: value})
        for flag in ("n_pred", "batch_size"):
            value = getattr(args, flag)
            if value is not None:
                if value < 1:
                    raise InputError(f"--{flag.replace('_', '-')}: must be >= 1, got {value}")
                tcfg = dataclasses.replace(tcfg, **{flag: value})
        if args.lr is not None:
            if not args.lr > 0:
                raise InputError(f"--lr: must be > 0, got {args.lr}")
            tcfg = dataclasses.replace(tcfg, lr=args.lr)
        if args.anchor_weight is not None:
            if not args.anchor_weight >= 0:
                raise InputError(f"--anchor-weight: must be >= 0, got {args.anchor_weight}")
            tcfg = dataclasses.replace(tcfg, anchor_weight=args.anchor_weight)
        if args.km_offroad_weight is not None:
            if not args.km_offroad_weight >= 0:
                raise InputError(f"--km-offroad-weight: must be >= 0, got {args.km_offroad_weight}")
            tcfg = dataclasses.replace(tcfg, km_cost=dataclasses.replace(
                tcfg.km_cost, offroad_weight=args.km_offroad_weight))
        logged = args.world in LOGGED_WORLDS
        if logged and args.synthetic:
            raise InputError(f"--world {args.world}: needs --data (the dataset's logged cars), not "
                             f"--synthetic")
        tcfg = dataclasses.replace(tcfg, world=args.world)
        init = None if args.init is None else policy_path(args.method, args.init)
        if args.imitation_steps is not None:
            if args.imitation_steps < 0:
                raise InputError(f"--imitation-steps: must be >= 0, got {args.imitation_steps}")
            tcfg = dataclasses.replace(tcfg, imitation_steps=args.imitation_steps)
        if args.synthetic:
            source = SyntheticSource(args.seed)
            if source.normaliser != fm.normaliser:
                print("note: --synthetic with a forward model trained on other statistics", file=sys.stderr)
        elif logged:
            from ppuu.train.logged_world import LoggedWorldSource

            ds = open_dataset_source(args.data, "actual", args.seed).dataset
            drift = 0.5 if args.max_drift is None else args.max_drift
            source = LoggedWorldSource(ds, seed=args.seed, max_drift=drift if drift > 0 else None,
                                       frame_uniform=(args.sampling or "window") == "window")
        else:
            drift = args.max_drift if args.max_drift is not None and args.max_drift > 0 else None
            source = open_dataset_source(args.data, "actual", args.seed, max_drift=drift,
                                         weighting=args.sampling or "episode")
        if args.dagger is not None:
            from ppuu.train.dagger import DaggerSource

            if args.synthetic or logged:
                raise InputError(f"--dagger: clones from the rounds with --data's validation batch "
                                 f"(not with --synthetic or --world {args.world})")
            if tcfg.imitation_steps < tcfg.steps:
                raise InputError(f"--dagger: imitation steps only (--imitation-steps "
                                 f"{tcfg.imitation_steps} < --steps {tcfg.steps})")
            source = DaggerSource(args.dagger, source, seed=args.seed)
        check = load_check_batch(args.check_batch) if args.check_batch else None
        validator = None
        if args.closed_loop:
            from cosim.learn.closed_loop import ClosedLoopConfig, ClosedLoopValidator

            if args.closed_loop < 0:
                raise InputError(f"--closed-loop: must be >= 0, got {args.closed_loop}")
            if args.closed_loop_every % tcfg.val_every:
                raise InputError(f"--closed-loop-every {args.closed_loop_every}: not a multiple of the "
                                 f"validation interval ({tcfg.val_every}; --val-every)")
            validator = ClosedLoopValidator(args.method, ClosedLoopConfig(
                episodes=args.closed_loop, every=args.closed_loop_every, max_steps=args.closed_loop_steps,
                shadow=args.closed_loop_shadow, protocol=args.closed_loop_protocol))
        fm_meta = checkpoints.read_meta(fm_path)
        provenance = {
            "command": "python scripts/train_policy.py " + " ".join(map(shlex.quote, argv if argv is not None
                                                                         else sys.argv[1:])),
            "method": args.method, "preset": args.preset, "seed": args.seed, "threads": args.threads,
            "code_version": code_version(),
            "fm": {"path": str(fm_path), "name": Path(fm_path).stem, "variant": fm.config.variant,
                   "weights_sha256": fm_meta["weights_sha256"]},
        }
        with tensorboard:
            res = train_policy(args.method, pcfg, tcfg, fm, source, args.out, seed=args.seed,
                               minutes=args.minutes, device=device, resume=not args.no_resume,
                               progress=not args.quiet, provenance=provenance, stop_after=args.stop_after,
                               callback=validator, init=init)
        if check is not None and res.model_path.name.startswith("model"):
            from ppuu.models.policy import load_policy, save_policy

            policy = load_policy(res.model_path)
            metrics = check_metrics(args.method, policy, load_forward_model(fm_path), check, tcfg)
            meta = checkpoints.read_meta(res.model_path)
            prov = dict(meta["provenance"])
            prov["check"] = {"batch": Path(args.check_batch).name, "threads": torch.get_num_threads(),
                             **metrics}
            save_policy(res.model_path, policy, provenance=prov)
            print("check batch:", json.dumps(metrics))
    except (InputError, CheckpointError, FlagError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    v = res.val
    if "closed_loop_success" in v:
        print(f"closed loop ({v['closed_loop_episodes']} val egos, <= {args.closed_loop_steps} steps): "
              f"success {v['closed_loop_success']:.2f}, failure {v['closed_loop_failure']:.2f} (collision "
              f"{v['closed_loop_collision']:.2f}, off-road {v['closed_loop_off_road']:.2f}), timeout "
              f"{v['closed_loop_timeout']:.2f}")
    print(f"{args.method} ({args.preset}, seed {args.seed}): {res.steps} steps in "
          f"{res.seconds / 60:.1f} min; val cost {v['cost']:.5f} (proximity {v['proximity']:.5f}, "
          f"lane {v['lane']:.5f}, offroad {v['offroad']:.5f}) over {v['horizon']} steps -> {res.model_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
