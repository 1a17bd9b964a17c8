#!/usr/bin/env python3
"""The paper's Table 2 in one command: milliseconds per simulation step and the action spread across seeds.

  python scripts/table2.py --data /work/data/i80-episodes --out docs/data/table2.json

*Time per step* (batch 1, one ego): every method's controller is called on the same consecutive
observations of dataset episodes (val split; 20-frame windows sliding by one frame, as in the
co-simulation), side by side in one run: CFM PL, CFM-KM PL, DFM-KM PL (shipped seed-1 policies; their
per-agent feature cache is warm after the first call), CFM-KM MPC (shipped CFM-KM forward model, 11
iterations of a 20-frame plan) and DFM-KM MPC (ppuu.control.dfm_km_mpc, the frames predicted once per
step by a learned model under zero actions: the shipped DFM-KM, and - "the same forward model" as
CFM-KM MPC, which is what the paper did - the shipped CFM-KM conditioned on the reference trajectory).
Medians over the timed steps (the first call of each controller is a warm-up and reported apart).

*Action spread* (paper appendix A): the three seeds of each policy method act on the same n dataset
examples (test split); the actions are clamped to +-3 std before un-normalising; per method and action
component, the mean and variance over seeds x examples normalise the actions; the per-example standard
deviation across the seeds (unbiased, over 3 values) is averaged over the examples.  The MPC rows of the
paper's spread columns vary the forward model's seed; one forward model per variant is shipped here, so
they are not measured (reported as null).

--bench adds the speed targets of issue 9 (JSON): a cpu-preset policy step at batch 1 and 150 (warm
cache and cold), and the DFM-KM / CFM-KM MPC time ratio with the same forward model.

*Opt-in speed settings* (rows with a suffix; neither is the paper's method, which predicts every step
and reads every pixel): the DFM-KM MPC rows once more with `PlanSchedule(predict_every=K)` (--predict-every
K, default 4; 1 leaves the rows out: ppuu.control.dfm_km_mpc; the plan is optimised every step, the
environment predicted every K-th step, T + K - 1 frames ahead, and shifted in between), with
`DfmKmMpcConfig(min_pixel=X)` (--min-pixel X, default 0.01; 0 leaves them out: ppuu.mpc, the learned
frames' faint haze of pixels <= X is not read), and with both.  A predict-every-K row's time per step is
the mean over a whole number of K-step cycles (a median would pick a step without a prediction).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from ppuu.control.catalog import names

PAPER = {
    "cfm-pl": {"ms": 1.2, "accel": 1.08, "turn": 1.00, "avg": 1.04},
    "cfm-km-pl": {"ms": 1.2, "accel": 1.07, "turn": 0.70, "avg": 0.88},
    "cfm-km-mpc": {"ms": 1162.6, "accel": 1.05, "turn": 0.77, "avg": 0.91},
    "dfm-km-mpc": {"ms": 509.5, "accel": 0.78, "turn": 0.83, "avg": 0.80},
}
METHODS = names("policy")
"""The learned-policy rows: the catalog's policies."""


def time_controller(ctl, obs_list) -> dict:
    """Wall time [ms] of ctl.act over the observations: the first call apart, then the median (and the
    mean); also the CPU time of this thread (one torch thread: all the work), which other processes
    on a shared machine inflate far less than the wall time."""
    ctl.reset(obs_list[0].agent_ids())
    times, cpu = [], []
    for obs in obs_list:
        t0, c0 = time.perf_counter(), time.thread_time()
        ctl.act(obs)
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    rest, cpu_rest = times[1:] or times, cpu[1:] or cpu
    return {"first_ms": times[0], "ms": statistics.median(rest), "ms_mean": statistics.fmean(rest),
            "ms_min": min(rest), "ms_std": statistics.pstdev(rest), "steps": len(rest),
            "cpu_ms": statistics.median(cpu_rest), "cpu_ms_mean": statistics.fmean(cpu_rest)}


def action_spread(policies, examples, batch_size: int = 100) -> dict:
    """The appendix-A spread of a method's seeds (policies) on ContextExamples."""
    import torch

    from ppuu.batch import with_ego

    outs = []
    for pol in policies:
        acts = []
        for i in range(0, len(examples.context_images), batch_size):
            sl = slice(i, i + batch_size)
            frames = with_ego(examples.context_images[sl], examples.ego_images[sl])
            acts.append(pol.act(frames, examples.context_states[sl]))
        outs.append(torch.cat(acts))
    a = torch.stack(outs).double()  # (seeds, n, 2) raw, clamped before un-normalising
    mu = a.mean(dim=(0, 1))
    sd = a.reshape(-1, 2).std(0)
    z = (a - mu) / sd
    per = z.std(0, unbiased=True).mean(0)  # (2,)
    return {"accel": float(per[0]), "turn": float(per[1]), "avg": float(per.mean()), "examples": a.shape[1],
            "seeds": a.shape[0]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset directory (scripts/make_dataset.py episodes)")
    p.add_argument("--policies", default=None, help="directory of METHOD-cpu-sSEED checkpoints (default: "
                   "the shipped ones in ppuu/assets/policy)")
    p.add_argument("--seeds", default="1,2,3", help="policy seeds of the spread (default 1,2,3)")
    p.add_argument("--cfm-km", default="cfm-km-cpu", help="CFM-KM forward model (path or shipped name)")
    p.add_argument("--dfm-km", default="dfm-km-cpu", help="DFM-KM forward model (path or shipped name)")
    p.add_argument("--steps", type=int, default=30, help="timed steps of the policies (default 30)")
    p.add_argument("--mpc-steps", type=int, default=4, help="timed steps of the MPCs (default 4)")
    p.add_argument("--episodes", type=int, default=2, help="episodes the steps are taken from (default 2)")
    p.add_argument("--examples", type=int, default=1000,
                   help="dataset examples of the spread (default 1000; 0: times only, no spread)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--predict-every", type=int, default=4,
                   help="also time DFM-KM MPC re-predicting every K steps (default 4; 1: not)")
    p.add_argument("--min-pixel", type=float, default=0.01,
                   help="also time DFM-KM MPC with this DfmKmMpcConfig.min_pixel (default 0.01; 0: not)")
    p.add_argument("--bench", action="store_true",
                   help="also the speed targets (policy b1 / b150, MPC ratio)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)

    import torch

    from cosim.errors import EXIT_BAD_INPUT, InputError
    from ppuu.batch import Batch
    from ppuu.checkpoint_ref import paths, shipped
    from ppuu.checkpoints import CheckpointError
    from ppuu.control.cfm_km_mpc import CfmKmMpcController
    from ppuu.control.dfm_km_mpc import DfmKmMpcController, PlanSchedule
    from ppuu.control.policy import PolicyController, observations_from_batch, resolve_fm
    from ppuu.control.predictors import ZeroActionPredictor, learned_predictor
    from ppuu.dataset import open_dataset
    from ppuu.models.policy import ASSETS, load_policy
    from ppuu.mpc import DfmKmMpcConfig

    torch.set_num_threads(args.threads)
    try:
        try:
            ds = open_dataset(args.data)
        except (OSError, ValueError) as exc:
            raise InputError(f"--data {args.data}: {exc}") from exc
        seeds = [int(s) for s in args.seeds.split(",")]
        pdir = Path(args.policies) if args.policies else ASSETS

        def ckpt(method, seed):
            path = paths(pdir / shipped("policy", method, seed))[0]
            if not path.exists():
                raise InputError(f"--policies {pdir}: no {path.name}")
            return path

        cfm_km, dfm_km = resolve_fm(args.cfm_km), resolve_fm(args.dfm_km)
        k = max(args.steps, args.mpc_steps) + 1
        index = ds.fixed_index("val", args.episodes, seed=11, n_cond=20, n_pred=k)
        batch = ds.batch(index)
        # One ego at a time (batch 1): the consecutive observations of each episode in turn.
        singles = [observations_from_batch(Batch(**{f: v[e:e + 1] for f, v in batch.__dict__.items()}), k)
                   for e in range(args.episodes)]
        controllers = {m: (lambda m=m: PolicyController(m, ckpt(m, seeds[0]))) for m in METHODS}
        controllers["cfm-km-mpc"] = lambda: CfmKmMpcController(cfm_km)
        # The project's DFM-KM MPC (run_cosim --predictor dfm-km@...): D's learned predictor.
        controllers["dfm-km-mpc"] = lambda: DfmKmMpcController(learned_predictor(str(dfm_km)))
        controllers["dfm-km-mpc (cfm-km fm, zero actions)"] = lambda: DfmKmMpcController(
            ZeroActionPredictor(cfm_km))
        kp, mp = args.predict_every, args.min_pixel
        # The opt-in settings (module docstring): name suffix -> (schedule, planner config).
        variants = {}
        if mp > 0:
            variants[f", min_pixel {mp}"] = (PlanSchedule(), DfmKmMpcConfig(min_pixel=mp))
        if kp > 1:
            variants[f", predict every {kp}"] = (PlanSchedule(predict_every=kp), DfmKmMpcConfig())
        if kp > 1 and mp > 0:
            variants[f", predict every {kp}, min_pixel {mp}"] = (PlanSchedule(predict_every=kp),
                                                                 DfmKmMpcConfig(min_pixel=mp))
        for suffix, (sched, cfg) in variants.items():
            controllers["dfm-km-mpc" + suffix] = lambda sched=sched, cfg=cfg: DfmKmMpcController(
                learned_predictor(str(dfm_km)), cfg, sched)
            controllers["dfm-km-mpc (cfm-km fm, zero actions)" + suffix] = lambda sched=sched, cfg=cfg: \
                DfmKmMpcController(ZeroActionPredictor(cfm_km), cfg, sched)
        timing = {}
        for name, make in controllers.items():
            n_steps = args.mpc_steps if "mpc" in name else args.steps
            cycles = "predict every" in name and kp > 1
            if cycles:  # whole cycles: the first call predicts, then every kp-th after kp - 1 without
                n_steps = kp * -(-n_steps // kp)
            runs = [time_controller(make(), obs[: n_steps + 1]) for obs in singles]
            if cycles:
                for r in runs:
                    r["ms"], r["cpu_ms"] = r["ms_mean"], r["cpu_ms_mean"]
            timing[name] = {"ms": statistics.median(r["ms"] for r in runs),
                            "cpu_ms": statistics.median(r["cpu_ms"] for r in runs),
                            "ms_std": statistics.median(r["ms_std"] for r in runs),
                            "first_ms": statistics.median(r["first_ms"] for r in runs),
                            "steps": sum(r["steps"] for r in runs)}
            t = timing[name]
            print(f"{name:40s} {t['ms']:10.2f} ms/step, CPU {t['cpu_ms']:.2f} ms  (first call "
                  f"{t['first_ms']:.1f} ms, {t['steps']} steps)", flush=True)
        spread = {}
        if args.examples > 0:
            ex = ds.context_examples("test", args.examples, seed=0)
            for m in METHODS:
                spread[m] = action_spread([load_policy(ckpt(m, s)) for s in seeds], ex)
                print(f"spread {m:12s} accel {spread[m]['accel']:.3f}  turn {spread[m]['turn']:.3f}  "
                      f"avg {spread[m]['avg']:.3f}", flush=True)
        result = {"data": str(args.data), "threads": args.threads, "predict_every": kp, "min_pixel": mp,
                  "timing_ms_per_step": timing,
                  "spread": spread, "paper": PAPER,
                  "policies": str(pdir), "seeds": seeds, "fm": {"cfm-km": str(cfm_km), "dfm-km": str(dfm_km)},
                  "episodes": [ds.episode(int(e)) for e in index.episodes]}
        if args.bench:
            from ppuu.bench.policy import bench_policy

            b = {f"policy_b{n}": bench_policy(ckpt("cfm-km-pl", seeds[0]), n, threads=args.threads)
                 for n in (1, 150)}
            # The ratios in wall time and, steadier on a shared machine, in CPU time (the `_cpu` keys).
            pairs = [("", "dfm-km-mpc (cfm-km fm, zero actions)", "dfm-km-mpc")]
            for suffix in variants:
                key = "_" + suffix.strip(", ").replace(" ", "_").replace(",", "")
                pairs.append((key, "dfm-km-mpc (cfm-km fm, zero actions)" + suffix, "dfm-km-mpc" + suffix))
            for key, same_fm, learned in pairs:
                for unit, field in (("", "ms"), ("_cpu", "cpu_ms")):
                    cfm = timing["cfm-km-mpc"][field]
                    b[f"dfm_over_cfm_km_mpc_same_fm{key}{unit}"] = timing[same_fm][field] / cfm
                    b[f"dfm_over_cfm_km_mpc{key}{unit}"] = timing[learned][field] / cfm
            result["bench"] = b
            print(json.dumps(b, indent=1))
    except (InputError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print()
    print("| method | ms per step (paper, GPU) | accel spread (paper) | turn spread (paper) "
          "| average (paper) |")
    print("|---|---:|---:|---:|---:|")
    rows = list(METHODS) + ["cfm-km-mpc", "dfm-km-mpc", "dfm-km-mpc (cfm-km fm, zero actions)"]
    rows += [m for m in timing if m not in rows and m not in PAPER]
    for m in rows:
        pp = PAPER.get(m, {})
        s = spread.get(m)

        def cell(key, s=s, pp=pp):
            ours = f"{s[key]:.2f}" if s else "n/a"
            return f"{ours} ({pp[key]:.2f})" if key in pp else ours

        ms = f"{timing[m]['ms']:.1f} ({pp['ms']})" if "ms" in pp else f"{timing[m]['ms']:.1f}"
        print(f"| {m} | {ms} | {cell('accel')} | {cell('turn')} | {cell('avg')} |")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
