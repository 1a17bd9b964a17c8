#!/usr/bin/env python3
"""Performance figures of the co-simulation, measured side by side in one run (see cosim/bench.py).

  python scripts/bench.py --json bench.json      # the full set (a few minutes)
  python scripts/bench.py --quick                # a smoke run of a few seconds' worth of each
  python scripts/bench.py --suite fm --json fm.json   # forward models (ppuu.bench.forward)
  python scripts/bench.py --suite agents --json a.json # ~150 IDM-, CFM-KM-PL- (cpu and paper presets) and
                                                       # DFM-KM-MPC-driven cars; the policies' profiles
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    p.add_argument("--slot", default="0500-0515")
    p.add_argument("--data", default=None, help="directory of trajectories-<slot>.txt (default: bundled)")
    p.add_argument("--suite", default="cosim", choices=("cosim", "fm", "agents"),
                   help="cosim: the co-simulation figures; fm: the forward models (ppuu.bench.forward); "
                        "agents: steps with ~150 IDM-, policy- and MPC-driven traffic vehicles")
    p.add_argument("--threads", type=int, default=1, help="torch threads of --suite fm")
    args = p.parse_args(argv)
    if args.suite == "fm":
        from ppuu.bench.forward import bench_forward_models

        text = json.dumps(bench_forward_models(quick=args.quick, threads=args.threads), indent=2)
        print(text)
        if args.json:
            Path(args.json).write_text(text + "\n")
        return 0
    from cosim.bench import run_all
    from cosim.world import get_world

    if args.suite == "agents":
        from cosim.bench import bench_learned_traffic

        res = bench_learned_traffic(get_world(args.data), args.slot, quick=args.quick)
        text = json.dumps(res, indent=2)
        print(text)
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
        if args.json:
            Path(args.json).write_text(text + "\n")
        return 0

    res = run_all(get_world(args.data), args.slot, quick=args.quick)
    text = json.dumps(res, indent=2)
    print(text)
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
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
