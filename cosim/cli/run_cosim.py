#!/usr/bin/env python3
"""The main job: run episodes of a controller on I-80 in SUMO and report crash rates.

Examples:
  python scripts/run_cosim.py                                  # DFM-KM MPC, bundled slot, replay traffic
  python scripts/run_cosim.py --episodes 3 --traffic replay --controller expert --out r.jsonl
  python scripts/run_cosim.py --traffic sumo --controller idm --episodes 10 --workers 2
  python scripts/run_cosim.py --traffic idm --controller idm    # every other car IDM-driven
  python scripts/run_cosim.py --traffic replay:0.5,idm:0.5      # half replayed, half IDM-driven
  python scripts/run_cosim.py --scenario stress --controller dfm-km-mpc
  python scripts/run_cosim.py --protocol ppuu --controller idm  # the PPUU evaluator's replay test
  python scripts/run_cosim.py --vehicle 123 --video episode.gif
  python scripts/run_cosim.py --episodes 1 --traffic cfm-km-pl --video learned.gif --video-every 2

Exit status: 0 every episode ran; 1 at least one episode failed (its record carries the error) or a
record could not be written (one line: where it was kept); 2 bad input (one line on stderr; checked
before anything runs, nothing written); 130 interrupted (Ctrl-C; 143 SIGTERM of a --workers run): one
line, the records so far kept, a rerun resumes.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from cosim.errors import EXIT_BAD_INPUT, EXIT_EPISODE_FAILED, EXIT_OK, InputError, one_line_warnings

DEFAULT_CONTROLLER = "dfm-km-mpc"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", default=DEFAULT_CONTROLLER,
                   help="controller name (dfm-km-mpc, expert, keep-lane, idm, ...), optionally "
                        "name@checkpoint; default %(default)s")
    p.add_argument("--predictor", default="constant-velocity",
                   help="environment predictor of a planner (constant-velocity; oracle: the log's future, "
                        "replay only)")
    p.add_argument("--options", default="", help="controller overrides, e.g. "
                   "offroad_weight=28.8,warm_start=true (DFM-KM: any KmCostConfig or DfmKmMpcConfig field)")
    p.add_argument("--traffic", default="replay",
                   help="NAME[:SHARE],... with NAME replay, sumo or a controller (idm, keep-lane, "
                        "name@checkpoint, ...): e.g. idm, replay:0.5,idm:0.5, sumo:0.3,keep-lane:0.7")
    p.add_argument("--slot", default="0500-0515", help="NGSIM slot name (default %(default)s)")
    p.add_argument("--data", default=None, help="directory of trajectories-<slot>.txt files "
                   "(default: the bundled recording, made on first use)")
    p.add_argument("--vehicle", type=int, action="append", help="ego vehicle id (repeatable)")
    p.add_argument("--episodes", type=int, default=3, help="number of episodes (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of SUMO and the traffic assignment")
    p.add_argument("--max-steps", type=int, default=None,
                   help="controlled steps before a timeout (default: the protocol's, 1500 for strict, none "
                        "for ppuu and v: the log's end)")
    p.add_argument("--protocol", default="strict",
                   help="evaluation protocol: strict (ours: whole study area, any overlap), ppuu (the PPUU "
                        "evaluator's) or v (the paper author's newer one); cosim.runtime.protocols, in every "
                        "key")
    p.add_argument("--sublane", type=float, default=None, metavar="RES",
                   help="SUMO sublane model with this lateral resolution [m] (slower; SUMO drivers then "
                        "see a straddling ego)")
    p.add_argument("--sumo", default="", help="SUMO overrides, e.g. car_follow_model=IDM,"
                   "lanechange_duration=2 (any SumoConfig field but the seed); recorded in the episode key")
    p.add_argument("--out", default=None, help="append one JSON record per episode to this JSONL file")
    p.add_argument("--no-resume", action="store_true", help="rerun episodes already in --out")
    p.add_argument("--workers", type=int, default=1, help="worker processes (one libsumo each)")
    p.add_argument("--backend", default=None, choices=["sequential", "process", "ray"],
                   help="default: process when --workers > 1, else sequential")
    p.add_argument("--ray-address", default=None, help="Ray cluster address for --backend ray")
    p.add_argument("--gui", action="store_true", help="watch in sumo-gui (traci; sequential)")
    p.add_argument("--video", default=None, help="write the first episode as a GIF or MP4: its raster "
                   "beside the road, every car coloured by what drives it (ego, learned policy, planner, "
                   "replay, SUMO; cosim.eval.video)")
    p.add_argument("--video-every", type=int, default=1, metavar="N",
                   help="--video: draw every N-th step (smaller files; plays in real time)")
    p.add_argument("--scenario", default=None, choices=["stress"], help="run a scripted scenario instead")
    p.add_argument("--stress-speed", default=None, help="stress test: cruise speeds [m/s], comma-separated")
    p.add_argument("--stress-gap", default=None, help="stress test: gaps to the leader [m], comma-separated")
    p.add_argument("--stress-decel", default=None, help="stress test: leader decelerations [m/s2]")
    p.add_argument("--stress-follower", default=None, choices=["sumo", "replay"],
                   help="stress test: the car behind reacts (sumo, default) or keeps its speed (replay)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def prepare(args) -> tuple:
    """Validate every input and build the tasks: (world, tasks, controller spec).  InputError for
    anything unusable, before any episode runs."""
    from cosim.eval.evaluate import Task
    from cosim.runtime import specs
    from cosim.runtime.episode import EpisodeConfig
    from cosim.runtime.keys import episode_key
    from cosim.runtime.world import get_world

    specs.check_gui(args.gui)
    specs.check_backend(args.backend)
    specs.check_count("--episodes", args.episodes)
    specs.check_count("--workers", args.workers)
    protocol = specs.validate_protocols(args.protocol)[0]
    max_steps = specs.check_max_steps(args.max_steps, [protocol])[protocol]
    specs.check_count("--seed", args.seed, 0)
    specs.check_count("--video-every", args.video_every)
    if args.video:
        from cosim.eval.video import check_video_path

        check_video_path(args.video)  # .mp4 without the video extra: refused here, before any episode
    spec = specs.validate_controller(args.controller, args.options, args.predictor)
    traffic = specs.parse_traffic(args.traffic)
    specs.check_oracle(spec, traffic)
    if args.sublane is not None and not (args.sublane > 0):
        raise InputError(f"--sublane {args.sublane}: expected a lateral resolution > 0 [m]")
    sumo = ",".join(filter(None, [args.sumo, f"sublane_resolution={args.sublane:g}" if args.sublane else ""]))
    specs.validate_sumo(sumo)
    specs.check_out(args.out)
    specs.check_data_dir(args.data)
    world = get_world(args.data)
    specs.check_slot(world, args.slot)
    if args.vehicle:
        specs.check_vehicles(world, args.slot, args.vehicle)
    vehicles = args.vehicle or world.pick_vehicles(args.slot, args.episodes)
    config = EpisodeConfig(max_steps=max_steps, gui=args.gui)
    tasks = []
    for vid in vehicles:
        start = int(world.log(args.slot).track(vid).frames[0])
        key = episode_key(world, args.slot, vid, start, spec, traffic, seed=args.seed, sumo=sumo,
                          protocol=protocol, max_steps=max_steps)
        tasks.append(Task(key, config, args.data, spec.factory_options()))
    return world, tasks, spec


def main(argv=None) -> int:
    one_line_warnings()  # data warnings as one line each, like the error: line
    args = parse_args(argv)
    import torch
    from tqdm import tqdm

    from cosim.eval.evaluate import BatchInterrupted, run_batch
    from cosim.eval.reporting import summary_lines
    from cosim.runtime.episode import Episode
    from cosim.runtime.results import results_lock, save_result

    # SUMO (and any other worker) shares the cores: one intra-op thread avoids OpenMP spin-waits that
    # turn a 10 ms planning step into hundreds (reference/cpu-cost-model.md).
    torch.set_num_threads(1)
    try:
        if args.scenario == "stress":
            from cosim.eval.scenarios import main_stress

            return main_stress(args)
        world, tasks, spec = prepare(args)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    predictor = spec.predictor
    print(f"{len(tasks)} episode(s): controller {args.controller}"
          f"{' (' + predictor + ' predictor)' if predictor else ''}"
          f"{' [' + spec.options + ']' if spec.options else ''}, traffic {tasks[0].key.traffic}, "
          f"slot {args.slot}, seed {args.seed}, protocol {tasks[0].key.protocol}")

    def line(r) -> None:
        extra = f" ({r.collision} with {r.collision_with})" if r.collision else ""
        err = f" error: {r.error}" if r.error else ""
        traffic = f" | traffic {r.vehicles}" if r.vehicles else ""
        if r.traffic_collisions or r.traffic_off_road:
            traffic += f", {r.traffic_collisions} traffic crashes, {r.traffic_off_road} off-road"
        # tqdm.write: the line goes above the progress bar (on stderr) instead of through it.
        tqdm.write(f"  vehicle {r.vehicle_id:>5}: {r.outcome:<13}{extra} {r.distance_m:6.1f} m in "
                   f"{r.time_s:5.1f} s, {r.mean_speed:5.1f} m/s, {r.ms_per_step:6.1f} ms/step{traffic}{err}",
                   file=sys.stdout)
        sys.stdout.flush()

    if args.video or args.gui:
        from contextlib import nullcontext

        from cosim.eval.evaluate import step_postfix
        from cosim.runtime.controller_factory import build_controller

        results = []
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        bar = tqdm(total=len(tasks), desc="episodes", unit="ep", disable=args.quiet, leave=False)
        try:
            with results_lock(args.out) if args.out else nullcontext():
                for i, t in enumerate(tasks):
                    cfg = replace(t.config, record_frames=bool(args.video) and i == 0)
                    controller = build_controller(t.key, world, dict(t.controller_options))
                    ep = Episode(world, t.key, controller, cfg)
                    r = ep.run(None if args.quiet else step_postfix(bar))
                    bar.update(1)
                    if args.out:
                        save_result(args.out, r)
                    line(r)
                    results.append(r)
                    if cfg.record_frames:
                        from cosim.eval.video import write_episode_video

                        write_episode_video(ep.trace, world, args.video, result=r, every=args.video_every,
                                            progress=not args.quiet)
                        tqdm.write(f"  video: {args.video}", file=sys.stdout)
        except KeyboardInterrupt:
            raise BatchInterrupted(len(results), len(tasks), args.out) from None
        finally:
            bar.close()
    else:
        backend = args.backend or ("process" if args.workers > 1 else "sequential")
        results = run_batch(tasks, backend=backend, workers=args.workers, out=args.out,
                            resume=not args.no_resume, progress=not args.quiet, on_result=line,
                            ray_address=args.ray_address)
    for text in summary_lines(results):
        print(text)
    if args.out:
        print(f"records: {args.out}")
    return EXIT_EPISODE_FAILED if any(r.outcome == "error" for r in results) else EXIT_OK


if __name__ == "__main__":
    from cosim.cli import guarded

    sys.exit(guarded(main))
