#!/usr/bin/env python3
"""Training that accumulates: continue every model of a plan for a wall-clock budget, in the background.

  i80-cosim campaign --plan docs/data/campaign/plan.json --data /work/data/ds-boxes \\
      --root runs/campaign --minutes 60 --jobs 2            # one leg of every run, two at a time
  i80-cosim campaign --plan docs/data/campaign/plan.json --report   # the ledger, best leg per run

A plan (JSON) lists runs: {"name", "method", "fm", "seed", "init", "args": [train-policy flags]}.  Each
invocation adds one *leg* per run: `train-policy` into ROOT/NAME/leg-K for --minutes, started from the
previous leg's final policy (leg 1 from the plan's `init`, a shipped name or a path).  A leg that was killed
is resumed with the flags it started with (ROOT/NAME/leg-K/leg.json), so a campaign survives kills and
reboots.  Each finished leg appends one row to the ledger (docs/data/campaign/ledger.jsonl): steps,
time, the validation metrics (closed-loop success, failure, off-road, the shadow bias where measured),
the weights' sha256, the commit.  Legs are compared by closed-loop val driving, never by val cost:
`--report` marks, per run, the leg with the highest closed-loop success (then the fewest failures); that
leg is the one to ship (`--ship` copies it into ppuu/assets/policy as SHIP_NAME with its provenance).

Exit status: 0 every leg finished, 1 a leg failed (its log is named), 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEFAULT_LEDGER = REPO / "docs" / "data" / "campaign" / "ledger.jsonl"


@dataclass(frozen=True)
class PlannedRun:
    """One model of a campaign plan."""

    name: str
    """Run name (directory under --root, key of the ledger)."""
    method: str
    """train-policy --method."""
    fm: str
    """train-policy --fm."""
    seed: int
    """train-policy --seed."""
    init: str
    """Leg 1 starts from this policy checkpoint (shipped name or path)."""
    args: tuple[str, ...] = ()
    """Further train-policy flags (identical in every leg)."""
    ship_name: str = ""
    """Name of the shipped checkpoint this run produces (ppuu/assets/policy/SHIP_NAME.*), if any."""
    metric_keys: tuple[str, ...] = field(default=("closed_loop_success", "closed_loop_failure",
                                                  "closed_loop_off_road", "closed_loop_collision",
                                                  "shadow_accel_bias", "cost", "anchor"))


def load_plan(path: Path) -> list[PlannedRun]:
    from cosim.errors import InputError

    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"--plan {path}: no such file") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from None
    runs = []
    for i, r in enumerate(raw.get("runs", [])):
        try:
            runs.append(PlannedRun(name=r["name"], method=r["method"], fm=r["fm"], seed=int(r["seed"]),
                                   init=r["init"], args=tuple(map(str, r.get("args", ()))),
                                   ship_name=r.get("ship_name", "")))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{path}: runs[{i}]: needs name, method, fm, seed, init ({exc})") from None
    if not runs or len({r.name for r in runs}) != len(runs):
        raise InputError(f"{path}: no runs, or two runs with one name")
    return runs


def legs(root: Path, run: PlannedRun) -> list[Path]:
    d = root / run.name
    return sorted((p for p in d.glob("leg-*") if p.is_dir()), key=lambda p: int(p.name.split("-")[1]))


def next_leg(root: Path, run: PlannedRun, minutes: float) -> tuple[Path, dict]:
    """The leg to run now and its settings: an unfinished leg resumes as it started, else a new one."""
    done = legs(root, run)
    if done and not (done[-1] / "model.safetensors").exists():
        leg = done[-1]
        return leg, json.loads((leg / "leg.json").read_text())
    k = len(done) + 1
    init = run.init if not done else str(done[-1] / "model")
    leg = root / run.name / f"leg-{k}"
    return leg, {"leg": k, "init": init, "minutes": minutes}


def train_command(run: PlannedRun, leg: Path, settings: dict, data: str) -> list[str]:
    return [sys.executable, "-m", "cosim.cli", "train-policy", "--method", run.method, "--fm", run.fm,
            "--seed", str(run.seed), "--data", data, "--out", str(leg), "--init", settings["init"],
            "--minutes", str(settings["minutes"]), "--quiet", *run.args]


def run_leg(run: PlannedRun, root: Path, minutes: float, data: str, ledger: Path) -> tuple[str, int, Path]:
    leg, settings = next_leg(root, run, minutes)
    leg.mkdir(parents=True, exist_ok=True)
    (leg / "leg.json").write_text(json.dumps(settings, indent=1) + "\n")
    log = leg / "train.log"
    with open(log, "a") as f:
        rc = subprocess.run(train_command(run, leg, settings, data), stdout=f, stderr=subprocess.STDOUT,
                            cwd=REPO).returncode
    if rc == 0 and (leg / "model.json").exists():
        append_ledger(ledger, ledger_row(run, leg, settings))
    return run.name, rc, log


def ledger_row(run: PlannedRun, leg: Path, settings: dict) -> dict:
    from cosim.version import code_version

    meta = json.loads((leg / "model.json").read_text())
    prov = meta.get("provenance", {})
    val = prov.get("val", {})
    return {"run": run.name, "leg": settings["leg"], "init": settings["init"], "minutes": settings["minutes"],
            "steps": prov.get("steps"), "training_seconds": prov.get("training_seconds"),
            **{k: val[k] for k in run.metric_keys if k in val},
            "weights_sha256": meta.get("weights_sha256"), "commit": code_version(), "dir": str(leg)}


def append_ledger(path: Path, row: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(row, sort_keys=True) + "\n")


def read_ledger(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def best_leg(rows: list[dict], run: str) -> dict | None:
    """The leg of `run` with the highest closed-loop val success, then the fewest failures, then the
    latest: selection by driving, never by the open-loop cost."""
    mine = [r for r in rows if r["run"] == run and "closed_loop_success" in r]
    if not mine:
        return None
    return max(mine, key=lambda r: (r["closed_loop_success"], -r.get("closed_loop_failure", 1.0), r["leg"]))


def report(rows: list[dict], runs: list[PlannedRun]) -> str:
    cols = ("leg", "steps", "training_seconds", "closed_loop_success", "closed_loop_failure",
            "closed_loop_off_road", "shadow_accel_bias", "commit")
    lines = ["| run | " + " | ".join(cols) + " | best |", "|" + "---|" * (len(cols) + 2)]
    for run in runs:
        best = best_leg(rows, run.name)
        for r in (r for r in rows if r["run"] == run.name):
            cells = [f"{r[c]:.5g}" if isinstance(r.get(c), float) else str(r.get(c, "-")) for c in cols]
            lines.append(f"| {run.name} | " + " | ".join(cells) + f" | {'*' if r is best else ''} |")
    return "\n".join(lines)


def ship(rows: list[dict], run: PlannedRun, check: bool = True) -> Path:
    from cosim.errors import InputError
    from ppuu.control.policy import ASSETS

    if not run.ship_name:
        raise InputError(f"run {run.name}: the plan gives no ship_name")
    best = best_leg(rows, run.name)
    if best is None:
        raise InputError(f"run {run.name}: no finished leg with a closed-loop validation in the ledger")
    src = Path(best["dir"]) / "model"
    dst = ASSETS / run.ship_name
    for suffix in (".safetensors", ".json"):
        shutil.copyfile(src.with_suffix(suffix), dst.with_suffix(suffix))
    if check:
        record_check(run, dst, best)
    return dst


def record_check(run: PlannedRun, path: Path, leg: dict) -> None:
    """Record the shipped policy's metric on the shipped check batch (`ppuu.train.policy.check_metrics`,
    through the run's forward model, one thread) and the ledger row it was chosen by, in its provenance:
    what tests/ppuu/test_policy_shipped.py reproduces."""
    import torch

    from ppuu import checkpoints
    from ppuu.control.policy import CHECK_BATCH, load_check_batch, resolve_fm
    from ppuu.models import load_forward_model
    from ppuu.models.policy import load_policy, save_policy
    from ppuu.train.policy import check_metrics
    from ppuu.train.policy_config import PolicyTrainConfig

    torch.set_num_threads(1)
    policy = load_policy(path)
    prov = dict(checkpoints.read_meta(path, kind="policy")["provenance"])
    cfg = PolicyTrainConfig.from_dict(prov["run"]["train"])
    fm = load_forward_model(resolve_fm(run.fm))
    metrics = check_metrics(run.method, policy, fm, load_check_batch(), cfg)
    prov["check"] = {"batch": CHECK_BATCH.name, "threads": 1, **metrics}
    prov.setdefault("method", run.method)
    prov.setdefault("seed", run.seed)
    prov["campaign"] = {k: v for k, v in leg.items() if k != "dir"}
    save_policy(path, policy, provenance=prov)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--plan", required=True, help="the campaign plan (JSON)")
    p.add_argument("--data", help="dataset directory (make-dataset episodes; --no-frames suffices)")
    p.add_argument("--root", default="runs/campaign", help="run directories (default %(default)s)")
    p.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of each new leg")
    p.add_argument("--jobs", type=int, default=2, help="runs trained at once (one thread each)")
    p.add_argument("--only", default="", help="comma list of run names (default: all)")
    p.add_argument("--ledger", default=str(DEFAULT_LEDGER), help="the ledger (JSONL; default %(default)s)")
    p.add_argument("--report", action="store_true", help="print the ledger as a table; train nothing")
    p.add_argument("--ship", action="store_true",
                   help="copy each run's best leg to its ship_name; train nothing")
    args = p.parse_args(argv)

    from cosim.errors import EXIT_BAD_INPUT, InputError

    try:
        runs = load_plan(Path(args.plan))
        if args.only:
            want = set(args.only.split(","))
            unknown = want - {r.name for r in runs}
            if unknown:
                raise InputError(f"--only: no run named {', '.join(sorted(unknown))} in {args.plan}")
            runs = [r for r in runs if r.name in want]
        ledger = Path(args.ledger)
        if args.report or args.ship:
            rows = read_ledger(ledger)
            if args.ship:
                for r in runs:
                    print(f"{r.name}: shipped {ship(rows, r)}")
            else:
                print(report(rows, runs))
            return 0
        if not args.data:
            raise InputError("--data: the dataset directory is needed to train")
        if args.minutes <= 0 or args.jobs < 1:
            raise InputError("--minutes must be > 0 and --jobs >= 1")
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    root = Path(args.root)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(lambda r: run_leg(r, root, args.minutes, args.data, ledger), runs))
    failed = [(name, log) for name, rc, log in results if rc != 0]
    for name, log in failed:
        print(f"error: run {name}: train-policy failed (see {log})", file=sys.stderr)
    for name, rc, _ in results:
        if rc == 0:
            print(f"{name}: leg done")
    return 1 if failed else 0
