#!/usr/bin/env python3
"""Plot the loss curves of training runs: the training loss per step and the validation metrics.

  python scripts/plot_training.py runs/fm-cfm runs/fm-dfm-km --out docs/training-curves.png
  python scripts/plot_training.py runs/cfm-km-pl-s1/log.csv --out /tmp/policy.png --smooth 50

Each RUN is a run directory of scripts/train_forward_model.py or scripts/train_policy.py (its log.csv,
one row per step, and val.csv, one row per validation) or the path of its log.csv.  Left: the training
loss (thin: every step; thick: a running mean over --smooth steps); right: the validation metric(s)
at each validation.  Forward-model runs show image and vehicle MSE with the copy-last baseline (dashed)
and a dotted line where the latent phase starts; policy runs show the val cost.  Several runs share
the axes, one colour each, labelled by their directory name.  Rows whose value is not finite (a skipped
step, the policy's cost during imitation) are left out.  Exit status 0, 2 on a missing or unreadable log.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import deque
from pathlib import Path

FORWARD_VAL = ("vehicle_mse", "image_mse")
"""Validation columns plotted for a forward-model run (val.csv of ppuu.train.forward)."""
POLICY_VAL = ("cost",)
"""Validation columns plotted for a policy run (val.csv of ppuu.train.policy)."""
BASELINE = "copy_last_vehicle_mse"
"""The forward model's copy-last baseline on the val batch, drawn dashed when present."""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directory, or its log.csv")
    p.add_argument("--out", required=True, help="output image (.png, or any format matplotlib writes)")
    p.add_argument("--smooth", type=int, default=None,
                   help="running-mean window of the training loss [steps] (default: 1/50 of the run)")
    p.add_argument("--title", default=None, help="figure title (default: none)")
    p.add_argument("--linear", action="store_true", help="linear y axes (default: log where all > 0)")
    args = p.parse_args(argv)

    from cosim.errors import EXIT_BAD_INPUT

    try:
        if args.smooth is not None and args.smooth < 1:
            raise LogError(f"--smooth: must be >= 1, got {args.smooth}")
        runs = [read_run(r) for r in args.runs]
        plot_runs(runs, Path(args.out), smooth=args.smooth, title=args.title, log_y=not args.linear)
    except LogError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(args.out)
    return 0


class LogError(ValueError):
    """A run's log is missing or not a training log (one line, exit 2)."""


def read_csv(path: Path) -> dict[str, list]:
    """Columns of a training CSV: numbers as floats (NaN where a cell is not a number), text as is."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None
    if not rows or "step" not in rows[0]:
        raise LogError(f"{path}: not a training log (no header with a 'step' column)")
    header = rows[0]
    cols: dict[str, list] = {name: [] for name in header}
    for row in rows[1:]:
        if len(row) != len(header):
            continue  # a row cut by a kill
        for name, cell in zip(header, row, strict=True):
            try:
                cols[name].append(float(cell))
            except ValueError:
                cols[name].append(cell)
    return cols


def read_run(run: str | Path) -> dict:
    """{'name', 'log', 'val' (None without val.csv), 'kind' ('forward' | 'policy')} of a run."""
    path = Path(run)
    log_path = path / "log.csv" if path.is_dir() else path
    if not log_path.is_file():
        raise LogError(f"{run}: no log.csv (a run directory of train_forward_model.py / train_policy.py)")
    log = read_csv(log_path)
    if "loss" not in log:
        raise LogError(f"{log_path}: no 'loss' column")
    val_path = log_path.with_name("val.csv")
    val = read_csv(val_path) if val_path.is_file() else None
    return {"name": log_path.parent.name or str(log_path.parent), "log": log, "val": val,
            "kind": "forward" if "phase" in log else "policy"}


def running_mean(values: list[float], window: int) -> list[float]:
    """Mean of the last `window` finite values at each position (NaN until one is seen)."""
    out, buf, total = [], deque(), 0.0
    for v in values:
        if math.isfinite(v):
            buf.append(v)
            total += v
            if len(buf) > window:
                total -= buf.popleft()
        out.append(total / len(buf) if buf else math.nan)
    return out


def _finite(xs: list, ys: list) -> tuple[list[float], list[float]]:
    pairs = [(x, y) for x, y in zip(xs, ys, strict=True)
             if isinstance(y, float) and math.isfinite(y)]
    return [x for x, _ in pairs], [y for _, y in pairs]


def plot_runs(runs: list[dict], out: Path, smooth: int | None = None, title: str | None = None,
              log_y: bool = True) -> Path:
    """Draw the runs' curves (module docstring) into `out`; returns it."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no display backend

    fig = Figure(figsize=(10, 3.6), dpi=110, layout="constrained")
    ax_train, ax_val = fig.subplots(1, 2)
    colours = [f"C{i}" for i in range(10)]
    positive = {"train": True, "val": True}
    for i, run in enumerate(runs):
        c = colours[i % len(colours)]
        log = run["log"]
        steps, loss = _finite(log["step"], log["loss"])
        if not steps:
            continue
        window = smooth or max(1, len(steps) // 50)
        ax_train.plot(steps, loss, color=c, lw=0.5, alpha=0.35)
        ax_train.plot(steps, running_mean(loss, window), color=c, lw=1.6,
                      label=f"{run['name']} (mean of {window})")
        positive["train"] &= min(loss) > 0
        if run["kind"] == "forward" and "latent" in log["phase"]:
            first = log["step"][log["phase"].index("latent")]
            ax_train.axvline(first, color=c, ls=":", lw=1.0, label=f"{run['name']}: latent from {first:.0f}")
            ax_val.axvline(first, color=c, ls=":", lw=1.0)
        val = run["val"]
        if val is None:
            continue
        names = FORWARD_VAL if run["kind"] == "forward" else POLICY_VAL
        styles = ("-o", "-s", "-^")
        for name, style in zip(names, styles, strict=False):
            if name not in val:
                continue
            xs, ys = _finite(val["step"], val[name])
            if xs:
                ax_val.plot(xs, ys, style, color=c, ms=3, lw=1.2, label=f"{run['name']}: {name}")
                positive["val"] &= min(ys) > 0
        if run["kind"] == "forward" and BASELINE in val:
            xs, ys = _finite(val["step"], val[BASELINE])
            if xs:
                ax_val.plot(xs, ys, "--", color=c, lw=1.0, label=f"{run['name']}: copy-last baseline")
                positive["val"] &= min(ys) > 0
    ax_train.set(xlabel="training step", ylabel="training loss", title="training loss")
    ax_val.set(xlabel="training step", ylabel="validation metric", title="validation (val split)")
    for ax, key in ((ax_train, "train"), (ax_val, "val")):
        if log_y and positive[key] and ax.lines:
            ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out, metadata={"Software": None} if out.suffix.lower() == ".png" else None)
    except (OSError, ValueError) as exc:
        raise LogError(f"--out {out}: {exc}") from None
    return out


if __name__ == "__main__":
    sys.exit(main())
