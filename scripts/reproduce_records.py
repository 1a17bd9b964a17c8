#!/usr/bin/env python3
"""Rerun a sample of committed episode records and check that today's code reproduces them.

A refactor or a speed-up must leave results unchanged: this reruns records from the committed JSONL files
(`docs/data/**/*.jsonl` by default) on the data they name and compares outcome, collision kind, steps
and final distance.  The sample is spread over (controller, traffic) cells: `--per-cell` records of each,
taken evenly through the cell, up to `--episodes` in all.

  python scripts/reproduce_records.py --episodes 30 --workers 2 --json runs/reproduce.json

What can be rerun: records with a data hash (`data_hash`) whose trajectories file is in the recordings
cache (`cosim.record.cache_dir`; the test-ego recordings are made by `evaluate.py --egos test` or
`make_dataset.py test-egos`), on the bundled net, with their checkpoints found among the shipped ones by
hash.  Records of scripted scenarios (stress) and of slow controllers (`--skip`, default cfm-km-mpc: an
hour an episode) are left out.  With `--baseline TREE` each episode also runs on another checkout (the
previous commit) and must match it bit for bit: committed records can be older than that commit, and
small drifts between their code and the baseline's are not this change's.  Exit status: 0 all
reproduced (with --baseline: all identical to it), 1 a mismatch (listed), 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from dataclasses import fields, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cosim.errors import EXIT_BAD_INPUT, EXIT_EPISODE_FAILED, EXIT_OK, InputError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DISTANCE_TOLERANCE_M = 1e-6
"""Final distances agree to this [m] (they are sums of float64 steps; a changed rounding of one log
action moves them by ~1e-13 m, a changed trajectory by centimetres or more)."""
DEFAULT_CAP = 1500
"""Step cap for a record that did not time out and has no cap (`run_cosim.py`'s default): the episode
ended before any cap, so any cap past its steps gives the same episode."""


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="*", help="JSONL record files (default: docs/data/**/*.jsonl)")
    p.add_argument("--episodes", type=int, default=30, help="records to rerun in all (default %(default)s)")
    p.add_argument("--per-cell", type=int, default=2, help="records per (controller, traffic) cell")
    p.add_argument("--max-steps", type=int, default=400,
                   help="leave out records longer than this many steps (cost; default %(default)s)")
    p.add_argument("--skip", default="cfm-km-mpc", help="controllers left out, comma-separated")
    p.add_argument("--data", action="append", default=[], metavar="DIR",
                   help="also look for the records' trajectories files here (repeatable; with sidecars, or "
                        "plain files hashed)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--baseline", default=None, metavar="TREE",
                   help="also run each episode with another checkout's scripts/run_cosim.py (e.g. the "
                        "previous commit, `git archive REV | tar -x -C TREE`) and compare bit for bit: the "
                        "committed records may come from older code than that")
    p.add_argument("--json", default=None, help="write the comparison here")
    return p.parse_args(argv)


def _recordings_by_hash(extra_dirs=()) -> dict[str, Path]:
    """data_hash -> trajectories file, over the recordings in the cache (their sidecars' sha256) and the
    trajectories files of `extra_dirs` (hashed)."""
    from cosim.record import cache_dir, file_sha256
    from cosim.runtime.results import HASH_DIGITS

    found = {}
    for side in sorted(cache_dir().glob("trajectories-*.json")):
        try:
            sha = json.loads(side.read_text()).get("trajectories_sha256", "")
        except (OSError, ValueError):
            continue
        txt = side.with_suffix(".txt")
        if sha and txt.is_file():
            found[sha[:HASH_DIGITS]] = txt
    for d in extra_dirs:
        for txt in sorted(Path(d).glob("trajectories-*.txt")):
            found[file_sha256(txt)[:HASH_DIGITS]] = txt
    return found


def _checkpoints_by_hash() -> dict[str, Path]:
    """Episode-key checkpoint hash (`cosim.runtime.specs.file_hash`) -> shipped checkpoint file."""
    from cosim.runtime.specs import file_hash

    out = {}
    for path in sorted((ROOT / "ppuu" / "assets").glob("*/*.safetensors")):
        out[file_hash(path)] = path
    return out


def _data_dir(slot: str, txt: Path, tmp: Path) -> Path:
    """A directory holding `txt` as trajectories-<slot>.txt (and its sidecar), as `--data` expects."""
    from cosim.record import sidecar_of

    d = tmp / txt.stem
    d.mkdir(parents=True, exist_ok=True)
    for src, name in ((txt, f"trajectories-{slot}.txt"), (sidecar_of(txt), f"trajectories-{slot}.json")):
        link = d / name
        if src.is_file() and not link.exists():
            link.symlink_to(src.resolve())
    return d


def _traffic_current(traffic: str, seen: dict[str, bool]) -> bool:
    """Whether a record's traffic mix still names checkpoints we ship (a 'NAME@REF#HASH' of weights
    since retrained is refused by `cosim.runtime.specs.validate_traffic`)."""
    if traffic not in seen:
        from cosim.runtime.specs import validate_traffic

        try:
            validate_traffic(traffic)
            seen[traffic] = True
        except InputError:
            seen[traffic] = False
    return seen[traffic]


def _baseline_run(tree: Path, r, cap: int, data: Path, checkpoint: Path | None, tmp: Path) -> dict:
    """The record of the same episode run by `tree`'s own `scripts/run_cosim.py` (its command line,
    which every version since the records were written accepts), or {'failed': why} without one."""
    import hashlib
    import os
    import subprocess

    ident = hashlib.sha256(r.id().encode()).hexdigest()[:16]  # one file per episode key
    out = tmp / f"baseline-{ident}.jsonl"
    controller = r.controller
    if checkpoint is not None:  # the same file in the baseline tree
        controller += "@" + str(tree / checkpoint.relative_to(ROOT))
    cmd = [sys.executable, str(tree / "scripts" / "run_cosim.py"), "--data", str(data), "--slot", r.slot,
           "--vehicle", str(r.vehicle_id), "--controller", controller, "--traffic", r.traffic, "--seed",
           str(r.seed), "--max-steps", str(cap), "--out", str(out), "--quiet"]
    if r.predictor:
        cmd += ["--predictor", r.predictor]
    if r.options:
        cmd += ["--options", r.options]
    if r.sumo:
        cmd += ["--sumo", r.sumo]
    if getattr(r, "protocol", "strict") != "strict":  # a baseline older than protocols runs strict only
        cmd += ["--protocol", r.protocol]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    if not out.is_file():
        return {"failed": (proc.stderr.strip().splitlines() or ["no record"])[-1]}
    return json.loads(out.read_text().splitlines()[-1])


def sample(records: list, per_cell: int, total: int) -> list:
    """`per_cell` records of each (controller, traffic) cell, evenly through it, round robin over the
    cells until `total`."""
    cells: dict = defaultdict(list)
    for r in records:
        cells[(r.controller, r.traffic)].append(r)
    picks = []
    for rows in cells.values():
        step = max(1, len(rows) // per_cell)
        picks.append(rows[step // 2::step][:per_cell])
    out = []
    for i in range(per_cell):
        out += [p[i] for p in picks if i < len(p)]
    return out[:total]


def main(argv=None) -> int:
    args = parse_args(argv)
    import tempfile

    from cosim.eval.evaluate import Task, main_exit, run_batch  # noqa: F401 (main_exit: __main__)
    from cosim.runtime.episode import EpisodeConfig
    from cosim.runtime.results import EpisodeKey, read_results

    # The campaign ledger (docs/data/campaign/) holds training legs, not episode records.
    files = [Path(f) for f in args.files] or sorted(p for p in (ROOT / "docs" / "data").glob("**/*.jsonl")
                                                    if p.parent.name != "campaign")
    try:
        for f in files:
            if not f.is_file():
                raise InputError(f"{f}: no such records file")
        for d in args.data:
            if not Path(d).is_dir():
                raise InputError(f"--data {d}: not a directory")
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    recordings, checkpoints = _recordings_by_hash(args.data), _checkpoints_by_hash()
    skip = {s for s in args.skip.split(",") if s}
    traffic_ok: dict[str, bool] = {}
    usable, why = [], defaultdict(int)
    for f in files:
        for r in read_results(f):
            if r.outcome == "error" or r.slot.startswith("stress") or r.controller in skip:
                why["scenario, error or skipped controller"] += 1
            elif r.data_hash not in recordings:
                why["data not in the cache"] += 1
            elif r.checkpoint and r.checkpoint not in checkpoints:
                why["checkpoint not shipped"] += 1
            elif not _traffic_current(r.traffic, traffic_ok):
                why["traffic checkpoint not shipped (retrained since)"] += 1
            elif r.steps > args.max_steps:
                why[f"longer than {args.max_steps} steps"] += 1
            else:
                usable.append(r)
    chosen = sample(usable, args.per_cell, args.episodes)
    print(f"{len(chosen)} of {len(usable)} rerunnable records ({dict(why)} left out)", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="reproduce-"))
    tasks, wanted, plan = [], {}, []
    for r in chosen:
        key = EpisodeKey(**{f.name: getattr(r, f.name) for f in fields(EpisodeKey)})
        cap = r.max_steps or (r.steps if r.outcome == "timeout" else DEFAULT_CAP)
        key = replace(key, max_steps=cap)
        options = (("checkpoint", str(checkpoints[r.checkpoint])),) if r.checkpoint else ()
        data = _data_dir(r.slot, recordings[r.data_hash], tmp)
        task = Task(key, EpisodeConfig(max_steps=cap), str(data), options)
        tasks.append(task)
        wanted[task.key.id()] = r
        plan.append((cap, data, checkpoints.get(r.checkpoint) if r.checkpoint else None))
    results = run_batch(tasks, backend="process" if args.workers > 1 else "sequential",
                        workers=args.workers, progress=True)
    rows, bad, base_bad = [], 0, 0
    for (task, new), (cap, data, ckpt) in zip(zip(tasks, results, strict=True), plan, strict=True):
        old = wanted[task.key.id()]
        same = (new.outcome == old.outcome and new.collision == old.collision and new.steps == old.steps
                and abs(new.distance_m - old.distance_m) <= DISTANCE_TOLERANCE_M)
        bad += not same
        row = {"slot": old.slot, "vehicle_id": old.vehicle_id, "controller": old.controller,
               "traffic": old.traffic, "seed": old.seed, "reproduced": same,
               "old": [old.outcome, old.collision, old.steps, old.distance_m],
               "new": [new.outcome, new.collision, new.steps, new.distance_m, new.error]}
        base = ""
        if args.baseline:
            b = _baseline_run(Path(args.baseline).resolve(), old, cap, data, ckpt, tmp)
            identical = "failed" not in b and (b["outcome"], b["collision"], b["steps"], b["distance_m"]) == (
                new.outcome, new.collision, new.steps, new.distance_m)
            base_bad += not identical
            row["baseline"] = b["failed"] if "failed" in b else [b["outcome"], b["collision"], b["steps"],
                                                                 b["distance_m"]]
            row["identical_to_baseline"] = identical
            base = f" | baseline {'identical' if identical else 'DIFFERS: ' + str(row['baseline'])}"
        rows.append(row)
        mark = "ok  " if same else "DIFF"
        print(f"{mark} {old.slot} {old.vehicle_id:>5} {old.controller:<12} {old.traffic[:40]:<40} "
              f"{old.outcome}/{old.collision or '-'} {old.distance_m:.6f} -> {new.outcome}/"
              f"{new.collision or '-'} {new.distance_m:.6f}{' ' + new.error if new.error else ''}{base}",
              flush=True)
    print(f"{len(rows) - bad} of {len(rows)} reproduced (outcome, collision, steps, distance within "
          f"{DISTANCE_TOLERANCE_M:g} m)")
    if args.baseline:
        print(f"{len(rows) - base_bad} of {len(rows)} bit-identical to the baseline {args.baseline}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"records": rows, "left_out": dict(why)}, indent=1) + "\n")
    return EXIT_EPISODE_FAILED if (base_bad if args.baseline else bad) else EXIT_OK


if __name__ == "__main__":
    from cosim.eval.evaluate import main_exit

    sys.exit(main_exit(main))
