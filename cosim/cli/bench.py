#!/usr/bin/env python3
"""Performance figures of the co-simulation, measured side by side in one run (see
cosim/bench/cosim_suite.py).

  python scripts/bench.py --json bench.json      # the full set (a few minutes)
  python scripts/bench.py --quick                # a smoke run of a few seconds' worth of each
  python scripts/bench.py --suite fm --json fm.json   # forward models (ppuu.bench.forward)
  python scripts/bench.py --suite agents --json a.json # ~150 IDM-, CFM-KM-PL- (cpu and paper presets) and
                                                       # DFM-KM-MPC-driven cars; the policies' profiles
  python scripts/bench.py --suite highway        # agent-steps/s against highway-env highway-v0
                                                 # (cosim.bench.highway; pip install -e ".[highway]")
  python scripts/bench.py --suite all --json all.json  # every suite, the split and the MPC ratio, and
                                                       # issue 19's targets (top-level "targets")
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

SUITES = ("cosim", "fm", "agents", "highway", "all")


def _print_cosim(res: dict) -> None:
    f, s = res["replay_floor"], res["cosim_replay"]
    mpc = res["dfm_km_mpc"]
    raw = res['sumo_raw']
    print(f"\nSUMO raw {raw['steps_per_s']:.0f} steps/s ({raw['mean_vehicles']:.0f} veh)"
          f" | replay floor {f['ms_per_step']:.2f} ms ({f['mean_vehicles']:.0f} veh) | full replay step "
          f"{s['ms_per_step']:.2f} ms (x{res['ratio_cosim_replay_to_floor']:.2f}) | full SUMO step "
          f"{res['cosim_sumo']['ms_per_step']:.2f} ms")
    a = res["cosim_agents"]
    parts = ", ".join(f"{k} {v:.1f}" for k, v in a["ms_parts"].items())
    print(f"controlled agents: {a['mean_agents']:.0f} IDM-driven agents, each with its raster, one act: "
          f"{a['steps_per_s']:.1f} steps/s ({a['ms_per_step']:.1f} ms, {a['ms_per_vehicle']:.3f} ms per "
          f"vehicle; {parts} ms)")
    r = res["render"]
    print(f"render {r['rasters_per_s']:.0f} rasters/s (batch 150), {r['ms_single']:.3f} ms single (torch), "
          f"{r['ms_single_fast']:.3f} ms single (NumPy fast path, used by the co-simulation)")
    for b, m in mpc.items():
        print(f"DFM-KM MPC {b}: predict {m['predict_ms']:.1f} ms + optimise {m['optimise_ms']:.1f} ms")


def _print_agents(res: dict) -> None:
    for k in ("idm", "cfm_km_pl", "cfm_km_pl_paper", "cfm_km_pl_paper_channels_last",
              "cfm_km_pl_paper_2threads", "dfm_km_mpc", "dfm_km_mpc_fast"):
        if k not in res:
            continue
        a = res[k]
        parts = ", ".join(f"{n} {v:.1f}" for n, v in a["ms_parts"].items())
        print(f"{k} ({a['traffic']}): {a['mean_agents']:.0f} agents, {a['steps']} steps: "
              f"{a['steps_per_s']:.2f} steps/s ({a['ms_per_step']:.1f} ms; {parts} ms; first act "
              f"{a['act_ms_first']:.0f} ms)")
    il = res["policy_interleaved"]
    print(f"policy passes interleaved (batch {il['batch']}, median of {il['rounds']} rounds): "
          + ", ".join(f"{k} {v:.1f} ms" for k, v in il["ms_median"].items()) + "; GFLOP/s "
          + ", ".join(f"{k} {v:.1f}" for k, v in il["gflop_per_s"].items()))
    for k, p in res["policy_profiles"].items():
        if isinstance(p, dict):
            parts = ", ".join(f"{n} {v:.1f}" for n, v in p["ms"].items())
            print(f"policy {k}: batch {p['batch']}, {p['ms_total']:.1f} ms ({parts} ms), "
                  f"{p['macs_per_vehicle']['total'] / 1e6:.1f} M MAC per vehicle, "
                  f"{p['gflop_per_s']:.1f} GFLOP/s")


def _print_highway(res: dict) -> None:
    h, c = res["highway_env"], res["cosim"]
    print(f"highway-env {h['version']} {h['config']['env_id']}: {h['mean_vehicles']:.0f} vehicles, "
          f"{h['steps_per_s']:.1f} steps/s, {h['agent_steps_per_s']:.0f} agent-steps/s | co-simulation, "
          f"SUMO traffic: {c['mean_vehicles']:.0f} vehicles, {c['steps_per_s']:.1f} steps/s, "
          f"{c['agent_steps_per_s']:.0f} agent-steps/s | per vehicle x{res['ratio_per_vehicle']:.1f} "
          f"(rounds " + ", ".join(f"{r:.1f}" for r in res["ratio_rounds"]) + f"; in CPU time "
          f"x{res['ratio_per_vehicle_cpu']:.1f})")


def _highway(world_of, slot: str, quick: bool) -> dict:
    """The highway suite's figures, or {"skipped": line} without highway-env (the line printed)."""
    from cosim.bench.highway import bench_highway_comparison, skip_line

    line = skip_line()
    if line is not None:
        print(line)
        return {"skipped": line}
    res = bench_highway_comparison(world_of(), slot, quick=quick)
    _print_highway(res)
    return res


def _write(args, res: dict, echo: bool = True) -> None:
    text = json.dumps(res, indent=2)
    if echo:
        print(text)
    if args.json:
        # Whole or not at all: --suite all rewrites the file after each suite, and a run killed while
        # writing must leave the previous suites' figures readable.
        path = Path(args.json)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(text + "\n")
        os.replace(tmp, path)


def run_suite_all(args, world_of) -> dict:
    """Every suite in one process, then issue 19's targets (`cosim.bench.targets`) read from them.  With
    --json the file is rewritten after each suite (the targets of the suites so far): a run stopped in
    a long suite keeps what it measured."""
    from cosim.bench.cosim_suite import bench_learned_traffic, run_all
    from cosim.bench.extras import bench_mpc_ratio, bench_split
    from cosim.bench.targets import assemble_targets, summary_lines
    from ppuu.bench.forward import bench_forward_models

    res: dict = {"slot": args.slot, "quick": args.quick, "load_average_start": list(os.getloadavg())}

    def save() -> None:
        _write(args, {**res, "targets": assemble_targets(res)}, echo=False)

    res["highway"] = _highway(world_of, args.slot, args.quick)
    save()
    res["cosim"] = run_all(world_of(), args.slot, quick=args.quick)
    _print_cosim(res["cosim"])
    save()
    res["agents"] = bench_learned_traffic(world_of(), args.slot, quick=args.quick)
    _print_agents(res["agents"])
    save()
    res["mpc"] = bench_mpc_ratio(world_of(), args.slot, steps=1 if args.quick else 4)
    m = res["mpc"]
    print(f"DFM-KM MPC / CFM-KM MPC step, the same forward model: x{m['ratio']:.3f} wall, "
          f"x{m['ratio_cpu']:.3f} CPU (learned DFM-KM: x{m['ratio_learned']:.3f} wall)")
    if args.quick:  # the split reads three 15-minute logs (tens of seconds): not a smoke run's
        res["split"] = {"skipped": "--quick: the split needs the three 15-minute recordings; run without it"}
    else:
        res["split"] = bench_split()
        print(f"split: recomputed in {res['split']['recompute_s']:.1f} s after reading the logs in "
              f"{res['split']['load_logs_s']:.1f} s")
    save()
    res["fm"] = bench_forward_models(quick=args.quick, threads=args.threads)
    res["load_average_end"] = list(os.getloadavg())
    res["targets"] = assemble_targets(res)
    print("\nissue 19 targets:")
    for line in summary_lines(res["targets"]):
        print("  " + line)
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    p.add_argument("--slot", default="0500-0515")
    p.add_argument("--data", default=None, help="directory of trajectories-<slot>.txt (default: bundled)")
    p.add_argument("--suite", default="cosim", choices=SUITES,
                   help="cosim: the co-simulation figures; fm: the forward models (ppuu.bench.forward); "
                        "agents: steps with ~150 IDM-, policy- and MPC-driven traffic vehicles; highway: "
                        "agent-steps/s against highway-env (optional extra, skipped without it); all: "
                        "every suite and issue 19's targets in one JSON")
    p.add_argument("--threads", type=int, default=1, help="torch threads of --suite fm")
    args = p.parse_args(argv)
    if args.suite == "fm":
        from ppuu.bench.forward import bench_forward_models

        _write(args, bench_forward_models(quick=args.quick, threads=args.threads))
        return 0

    def world_of():  # imported and built only by the suites that need it
        from cosim.runtime.world import get_world

        return get_world(args.data)

    if args.suite == "highway":
        _write(args, _highway(world_of, args.slot, args.quick), echo=False)
        return 0
    if args.suite == "all":
        _write(args, run_suite_all(args, world_of), echo=False)
        return 0
    if args.suite == "agents":
        from cosim.bench.cosim_suite import bench_learned_traffic

        res = bench_learned_traffic(world_of(), args.slot, quick=args.quick)
        _write(args, res)
        _print_agents(res)
        return 0
    from cosim.bench.cosim_suite import run_all

    res = run_all(world_of(), args.slot, quick=args.quick)
    _write(args, res)
    _print_cosim(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
