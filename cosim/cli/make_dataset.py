#!/usr/bin/env python3
"""Recorded SUMO traffic as NGSIM-format slot files, file checks, and the I-80 network build.

Examples:
  python scripts/make_dataset.py record --slot 0500-0515 --minutes 2 --seed 1 --out data/
  python scripts/make_dataset.py record --slot all --out data/          # the three 15-minute slots
  python scripts/make_dataset.py check data/trajectories-0500-0515.txt  # exit 0, or 2 + file:line error
  python scripts/make_dataset.py build-net                      # rebuild cosim/sumo_nets/i80/*.net.xml
  python scripts/make_dataset.py episodes --out /work/data/i80-episodes  # learning episodes (3 slots)
  python scripts/make_dataset.py test-egos --dataset /work/data/i80-episodes  # cosim/data/test-egos.json
  python scripts/make_dataset.py test-egos        # the same list, its split recomputed from the recordings
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from cosim.errors import EXIT_BAD_INPUT, InputError, one_line_warnings

# The parser imports nothing heavy (torch, SUMO: cosim.sim.network, cosim.record), so that --help and a bad
# flag answer at once; each subcommand imports what it runs.

EXIT_BAD_FILE = EXIT_BAD_INPUT


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("record", help="simulate a slot in SUMO and write it in the NGSIM format")
    r.add_argument("--slot", default="0500-0515",
                   help="slot to record (cosim.record.SLOTS), or all three (default %(default)s)")
    r.add_argument("--minutes", type=_positive_minutes, default=15.0,
                   help="recorded minutes (default %(default)s)")
    r.add_argument("--seed", type=int, default=1, help="SUMO and demand seed (default %(default)s)")
    r.add_argument("--out", default="data", help="output directory (default %(default)s)")
    r.add_argument("--force", action="store_true", help="overwrite existing slot files in --out")
    r.add_argument("--net", default=None, help="SUMO net (default: the bundled I-80 net)")
    r.add_argument("--noise", action="store_true",
                   help="add video-tracking-like position noise (0.3 ft lateral, 1 ft longitudinal)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")

    c = sub.add_parser("check", help="validate an NGSIM-format file and print a summary")
    c.add_argument("file", help="trajectories file (.txt, .csv, optionally .gz)")

    e = sub.add_parser("episodes", help="per-vehicle learning episodes (rasters, states, actions, costs)")
    e.add_argument("--slots", default="0400-0415,0500-0515,0515-0530",
                   help="comma-separated slots (default %(default)s)")
    e.add_argument("--data", default=None,
                   help="directory of trajectories-<slot>.txt (default: our recordings, 15 min, recorded if "
                        "missing)")
    e.add_argument("--out", required=True, help="output dataset directory")
    e.add_argument("--min-frames", type=int, default=50,
                   help="skip episodes with fewer valid frames (default %(default)s = 20 + 30)")
    e.add_argument("--split-seed", type=int, default=0,
                   help="seed of the 80/10/10 split (default %(default)s)")
    frames = e.add_mutually_exclusive_group()
    frames.add_argument("--frames", action="store_true",
                        help="also render and store every frame and its PPUU costs (frames.npy, ~33 GB for "
                        "the three slots, ~20 min of rendering); by default only the boxes are stored and "
                        "the loader renders each batch on its own thread, which keeps ahead of every "
                        "training step (docs/learning-data.md)")
    frames.add_argument("--no-frames", action="store_true",
                        help="boxes only: the default (kept so existing commands still run)")
    e.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    e.add_argument("--quiet", action="store_true", help="no progress bar")

    t = sub.add_parser("test-egos", help="the co-simulation egos of a dataset's test split, as a small JSON "
                       "list (cosim.learn.egos; evaluate.py --egos test)")
    t.add_argument("--dataset", default=None, help="dataset directory (make_dataset.py episodes); without it "
                   "the episodes and split are recomputed from the recordings as `episodes` makes them, "
                   "with the options below")
    t.add_argument("--data", default=None, help="the trajectories directory, if built from --data")
    t.add_argument("--slots", default="0400-0415,0500-0515,0515-0530", help="(no --dataset) slots")
    t.add_argument("--minutes", type=_positive_minutes, default=15.0, help="(no --dataset) recording minutes")
    t.add_argument("--seed", type=int, default=1, help="(no --dataset) recording seed")
    t.add_argument("--min-frames", type=int, default=50, help="(no --dataset) as `episodes --min-frames`")
    t.add_argument("--split-seed", type=int, default=0, help="(no --dataset) as `episodes --split-seed`")
    t.add_argument("--out", default=None, help="output JSON (default: cosim/data/test-egos.json)")

    b = sub.add_parser("build-net",
                       help="rebuild the I-80 nets from cosim/sumo_nets/i80/*.xml with netconvert")
    b.add_argument("--sources", default=None,
                   help="directory of the plain-XML sources (default: cosim/sumo_nets/i80, the bundled ones)")
    b.add_argument("--out-dir", default=None,
                   help="where i80.net.xml / i80_hov.net.xml go (default: the sources' directory)")
    return p.parse_args(argv)


def _positive_minutes(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number of minutes, got {text!r}")
    return value


def cmd_record(args: argparse.Namespace) -> int:
    from cosim.record import SLOTS, TrackingNoise, check_output_dir, record, slot_file_names, write_recording
    from cosim.sim.network import DEFAULT_NET, RoadMap

    if args.slot != "all" and args.slot not in SLOTS:
        raise InputError(f"--slot {args.slot!r}: unknown; available: {', '.join(SLOTS)}, all")
    if args.net is None:
        args.net = str(DEFAULT_NET)
    slots = list(SLOTS) if args.slot == "all" else [args.slot]
    # Everything that can go wrong with the output or the net is checked before minutes of simulation.
    names = [name for slot in slots for name in slot_file_names(slot)]
    check_output_dir(args.out, names, overwrite=args.force)
    RoadMap.load(args.net)
    for slot in slots:
        t0 = time.perf_counter()
        rec = record(slot, minutes=args.minutes, seed=args.seed, net_file=args.net,
                     noise=TrackingNoise() if args.noise else None, progress=not args.quiet)
        txt, sidecar = write_recording(rec, args.out)
        s, n = rec.meta["summary"], rec.meta["counts"]
        print(f"{txt}: {n['vehicles']} vehicles, {n['rows']} rows, mean speed "
              f"{s['mean_speed_mps']:.2f} m/s, {s['mean_vehicles_in_area']:.0f} vehicles in the area "
              f"({s['density_veh_per_km_lane']:.1f} veh/km/lane), halting {s['halting_share']:.1%}, "
              f"{time.perf_counter() - t0:.1f} s")
        print(f"{sidecar}: provenance")
    return 0


def summary(path: str) -> dict:
    """Summary of a valid NGSIM file (raises NgsimFormatError on a bad one, `SidecarMismatch` on a
    recording that is not the file its sidecar describes)."""
    from cosim.ngsim import FOOT, read_ngsim
    from cosim.record import verified_sha256

    digest = verified_sha256(path)
    table = read_ngsim(path, on_error="raise")
    rows = table.rows
    return {
        "file": path,
        "sha256": digest,
        "vehicles": table.n_vehicles,
        "rows": table.n_rows,
        "frames": table.n_frames,
        "frame_range": table.frame_range,
        "lanes": list(table.lanes),
        "mean_speed_mps": round(float(rows["v_vel"].mean()) * FOOT, 3) if len(rows) else None,
    }


def cmd_check(args: argparse.Namespace) -> int:
    try:
        info = summary(args.file)
    except OSError as exc:
        print(f"{args.file}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_FILE
    print(json.dumps(info))
    return 0


def cmd_build_net(args: argparse.Namespace) -> int:
    from cosim.sim.net_build import build_network
    from cosim.sim.network import DEFAULT_NET, HOV_NET, I80_DIR, NetworkError

    sources = args.sources or str(I80_DIR)
    out_dir = Path(args.out_dir or sources)
    try:
        for hov, name in ((False, DEFAULT_NET.name), (True, HOV_NET.name)):
            out = out_dir / name
            before = out.read_bytes() if out.is_file() else None
            built = build_network(sources, out, hov=hov)
            # An unchanged net keeps its bytes (build_network), so the tree stays clean and every
            # recording's and result's net_hash stays valid.
            print(f"{built}{' (unchanged)' if before == built.read_bytes() else ''}")
    except NetworkError as exc:  # a missing source is bad input (2), a failing netconvert is not (1)
        print(str(exc), file=sys.stderr)
        return EXIT_BAD_INPUT if isinstance(exc, InputError) else 1
    return 0


def cmd_episodes(args: argparse.Namespace) -> int:
    from cosim.learn.dataset_build import BuildConfig, build

    # Bad input (a missing or malformed slot file, an unknown slot, an existing dataset) is an InputError:
    # `main` prints its one line and exits 2.
    manifest = build(BuildConfig(
        slots=tuple(s.strip() for s in args.slots.split(",") if s.strip()), out=Path(args.out),
        data_dir=Path(args.data) if args.data else None, min_frames=args.min_frames,
        split_seed=args.split_seed, store_frames=args.frames, overwrite=args.overwrite,
        progress=not args.quiet))
    c = manifest["counts"]
    print(f"{args.out}: {c['episodes']} episodes, {c['frames']} frames "
          f"(skipped {c['skipped_short']} shorter than {c['min_frames']}, "
          f"{c['skipped_no_valid_frames']} without valid frames), "
          f"clipped actions a0 {c['clipped_a0']} a1 {c['clipped_a1']} of {c['actions']}, "
          f"{manifest['bytes_total'] / 1e9:.2f} GB, {manifest['timings_s']['total']:.0f} s")
    return 0


def cmd_test_egos(args: argparse.Namespace) -> int:
    import shlex

    from cosim.learn.egos import DEFAULT_PATH, SplitConfig, write_test_egos

    out = Path(args.out) if args.out else DEFAULT_PATH
    command = "python scripts/make_dataset.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    recompute = SplitConfig(tuple(s.strip() for s in args.slots.split(",") if s.strip()), args.minutes,
                            args.seed, args.min_frames, args.split_seed)
    doc = write_test_egos(args.dataset, out, data_dir=args.data, command=command,
                          recompute=None if args.dataset else recompute)
    counts = ", ".join(f"{slot} {len(rows)}" for slot, rows in doc["egos"].items())
    where = (f"manifest {doc['dataset']['manifest_sha256'][:12]}" if doc["dataset"]["manifest_sha256"]
             else "split recomputed from the recordings")
    print(f"{out}: test egos {counts} (of {doc['dataset']['test_episodes']} test episodes of "
          f"{doc['dataset']['episodes']}; {where})")
    return 0


def main(argv=None) -> int:
    """Run a subcommand; bad input (`InputError`, NGSIM format errors included) is one line on stderr and
    exit status 2."""
    one_line_warnings()  # data warnings as one line each, like the error: line
    args = parse_args(argv)
    try:
        return _dispatch(args)
    except InputError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_BAD_INPUT


def _dispatch(args: argparse.Namespace) -> int:
    return {"record": cmd_record, "check": cmd_check, "build-net": cmd_build_net,
            "episodes": cmd_episodes, "test-egos": cmd_test_egos}[args.command](args)


if __name__ == "__main__":
    from cosim.cli import guarded

    sys.exit(guarded(main))
