#!/usr/bin/env python3
"""Recorded SUMO traffic as NGSIM-format slot files, file checks, and the I-80 network build.

Examples:
  python scripts/make_dataset.py record --slot 0500-0515 --minutes 2 --seed 1 --out data/
  python scripts/make_dataset.py record --slot all --out data/          # the three 15-minute slots
  python scripts/make_dataset.py check data/trajectories-0500-0515.txt  # exit 0, or 2 + file:line error
  python scripts/make_dataset.py build-net                              # rebuild sumo_nets/i80/*.net.xml
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cosim.errors import EXIT_BAD_INPUT, InputError  # noqa: E402
from cosim.network import DEFAULT_NET, HOV_NET, I80_DIR, NetworkError, RoadMap, build_network  # noqa: E402
from cosim.ngsim import FOOT, read_ngsim  # noqa: E402
from cosim.record import (  # noqa: E402
    SLOTS,
    TrackingNoise,
    check_output_dir,
    record,
    slot_file_names,
    verified_sha256,
    write_recording,
)

EXIT_BAD_FILE = EXIT_BAD_INPUT


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("record", help="simulate a slot in SUMO and write it in the NGSIM format")
    r.add_argument("--slot", default="0500-0515", choices=[*SLOTS, "all"],
                   help="slot to record, or all three (default %(default)s)")
    r.add_argument("--minutes", type=_positive_minutes, default=15.0,
                   help="recorded minutes (default %(default)s)")
    r.add_argument("--seed", type=int, default=1, help="SUMO and demand seed (default %(default)s)")
    r.add_argument("--out", default="data", help="output directory (default %(default)s)")
    r.add_argument("--force", action="store_true", help="overwrite existing slot files in --out")
    r.add_argument("--net", default=str(DEFAULT_NET), help="SUMO net (default: the bundled I-80 net)")
    r.add_argument("--noise", action="store_true",
                   help="add video-tracking-like position noise (0.3 ft lateral, 1 ft longitudinal)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")

    c = sub.add_parser("check", help="validate an NGSIM-format file and print a summary")
    c.add_argument("file", help="trajectories file (.txt, .csv, optionally .gz)")

    b = sub.add_parser("build-net", help="rebuild the I-80 nets from sumo_nets/i80/*.xml with netconvert")
    b.add_argument("--sources", default=str(I80_DIR), help="directory of the plain-XML sources")
    b.add_argument("--out-dir", default=str(I80_DIR), help="where i80.net.xml / i80_hov.net.xml go")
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
    out_dir = Path(args.out_dir)
    try:
        for hov, name in ((False, DEFAULT_NET.name), (True, HOV_NET.name)):
            print(build_network(args.sources, out_dir / name, hov=hov))
    except NetworkError as exc:  # a missing source is bad input (2), a failing netconvert is not (1)
        print(str(exc), file=sys.stderr)
        return EXIT_BAD_INPUT if isinstance(exc, InputError) else 1
    return 0


def main(argv=None) -> int:
    """Run a subcommand; bad input (`InputError`, NGSIM format errors included) is one line on stderr and
    exit status 2."""
    args = parse_args(argv)
    try:
        return _dispatch(args)
    except InputError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_BAD_INPUT


def _dispatch(args: argparse.Namespace) -> int:
    return {"record": cmd_record, "check": cmd_check, "build-net": cmd_build_net}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
