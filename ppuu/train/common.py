"""What the forward-model and policy training loops share: seeds, CSV logs, optimiser state, the budget
check and the end of a run, and the flag checks of their command-line front ends.

Both loops follow one contract (ppuu.train.forward, ppuu.train.policy): step k draws its batch, noise
and dropout from `step_seed(seed, k)`; `log.csv` has one row per step, `val.csv` one per validation;
`last.*` + `train_state.*` are written at each validation (a rerun resumes there, bit for bit),
`model.*` and `summary.json` when the run ends.

TensorBoard (optional, the `tb` extra): inside `with TensorBoardLogs(run_dir, log_dir):` every row the loop
appends to run_dir/log.csv or val.csv is also written to log_dir as scalars (`train/<column>`,
`val/<column>`, at the row's step).  It only reads what the CSV rows already hold, after they are
written: the CSV logs and the checkpoints are the same with and without it.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

LOG_FILES = ("log.csv", "val.csv")


class FlagError(ValueError):
    """A training flag is unusable; the message names the flag (the scripts print it and exit 2)."""


def step_seed(seed: int, step: int) -> int:
    """The seed of training step `step` (batch, latent noise, dropout); negative steps are set-up draws."""
    return (seed * 1_000_003 + step * 7919 + 12345) % (2**62)


def training_device(device: str, threads: int, minutes: float | None) -> str:
    """Check the flags every training script takes and apply --threads; returns the torch device.

    device: 'auto' (CUDA when present), 'cpu', 'cuda' or 'cuda:N'.
    """
    if minutes is not None and not minutes > 0:
        raise FlagError(f"--minutes: must be > 0, got {minutes}")
    if threads < 1:
        raise FlagError(f"--threads: must be >= 1, got {threads}")
    resolved = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    if resolved.startswith("cuda") and not torch.cuda.is_available():
        raise FlagError(f"--device {resolved}: CUDA is not available")
    torch.set_num_threads(threads)
    return resolved


def csv_append(path: Path, header: list[str], row: list) -> None:
    """Append `row` to the CSV file, writing `header` first when the file is new (and mirror it to
    TensorBoard when a `TensorBoardLogs` is open on the file's directory)."""
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(header)
        w.writerow(row)
    if _TENSORBOARD:
        mirror = _TENSORBOARD.get(path.parent.resolve())
        if mirror is not None:
            mirror.add(path.name, header, row)


def csv_truncate(path: Path, max_step: int) -> None:
    """Drop rows after `max_step` (written after the checkpoint a resume starts from)."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    keep = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= max_step]
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(keep)


def prepare_logs(out: Path, resumed_step: int | None) -> None:
    """Start the CSV logs of a run: a fresh run removes old ones; a resume at step k keeps the step rows
    before k and the validation rows up to k (those are what the interrupted run had checkpointed)."""
    if resumed_step is None:
        for name in LOG_FILES:
            (out / name).unlink(missing_ok=True)
    else:
        csv_truncate(out / "log.csv", resumed_step - 1)
        csv_truncate(out / "val.csv", resumed_step)
    mirror = _TENSORBOARD.get(Path(out).resolve()) if _TENSORBOARD else None
    if mirror is not None:
        mirror.start(Path(out), resumed_step)


# -- TensorBoard ----------------------------------------------------------------------------------

TB_SECTIONS = {"log.csv": "train", "val.csv": "val"}
"""CSV log -> prefix of its scalars' tags in TensorBoard."""
TB_HINT = 'pip install -c constraints.txt -e ".[tb]"'

_TENSORBOARD: dict[Path, TensorBoardLogs] = {}  # run directory (resolved) -> its open mirror


def summary_writer_class():
    """torch.utils.tensorboard.SummaryWriter; FlagError (one line) when the tensorboard package is absent."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # torch raises ImportError when the tensorboard package is missing
        raise FlagError(f"--tensorboard: the tensorboard package is not installed ({TB_HINT})") from None
    return SummaryWriter


def csv_scalars(header: list[str], row: list) -> Iterator[tuple[str, float]]:
    """(name, value) of the numeric cells of a log row, the step column left out.

    Text cells (the forward model's phase) are skipped; a JSON object cell (the policy's `extra`
    column) gives one scalar per numeric entry, under the entry's own name.
    """
    for name, cell in zip(header[1:], row[1:], strict=False):
        text = str(cell)
        if text.startswith("{"):
            for key, value in json.loads(text).items():
                if isinstance(value, int | float):
                    yield key, float(value)
            continue
        try:
            yield name, float(text)
        except ValueError:
            continue


class TensorBoardLogs:
    """Mirror a run's CSV logs into a TensorBoard log directory while open (a `with` block).

    run_dir: the training run's --out (where log.csv / val.csv are written); log_dir: the TensorBoard
    directory (None: do nothing).  Construction checks that tensorboard is installed (FlagError).
    The writer opens when the loop calls `prepare_logs`: a fresh run hides the events an earlier run left
    in log_dir (purge_step 0), a resume at step k hides those at steps >= k, as the CSVs drop their rows,
    and writes again the validation row at k that val.csv keeps.
    """

    def __init__(self, run_dir: str | Path, log_dir: str | Path | None) -> None:
        self.run_dir = Path(run_dir)
        self.log_dir = None if log_dir is None else Path(log_dir)
        self._writer_class = summary_writer_class() if self.log_dir is not None else None
        self._writer = None

    def __enter__(self) -> TensorBoardLogs:
        if self.log_dir is not None:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            _TENSORBOARD[self.run_dir.resolve()] = self
        return self

    def __exit__(self, *exc) -> None:
        if self.log_dir is not None:
            _TENSORBOARD.pop(self.run_dir.resolve(), None)
            self.close()

    def start(self, out: Path, resumed_step: int | None) -> None:
        """Open the writer for a fresh run (resumed_step None) or a resume at `resumed_step`."""
        self.close()
        self._writer = self._writer_class(log_dir=str(self.log_dir),
                                          purge_step=0 if resumed_step is None else resumed_step)
        if resumed_step is None:
            return
        for name in LOG_FILES:  # rows the CSVs keep at or after the resume step (val.csv's row k)
            path = out / name
            if not path.exists():
                continue
            with open(path, newline="") as f:
                rows = list(csv.reader(f))
            for row in rows[1:]:
                if row and int(row[0]) >= resumed_step:
                    self.add(name, rows[0], row)

    def add(self, file_name: str, header: list[str], row: list) -> None:
        """Write one CSV row of `file_name` (log.csv / val.csv) as scalars at its step."""
        if self._writer is None:
            self.start(self.run_dir, None)
        section = TB_SECTIONS.get(file_name, Path(file_name).stem)
        step = int(row[0])
        for name, value in csv_scalars(header, row):
            self._writer.add_scalar(f"{section}/{name}", value, step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list]:
    """The optimiser's state as flat named tensors (for safetensors) and its JSON-able param groups."""
    sd = opt.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for key, val in st.items():
            tensors[f"{idx}.{key}"] = val if isinstance(val, torch.Tensor) else torch.tensor(val)
    return tensors, sd["param_groups"]


def restore_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: list) -> None:
    """Inverse of `optimizer_tensors`."""
    state: dict[int, dict] = {}
    for name, val in tensors.items():
        idx, key = name.split(".", 1)
        state.setdefault(int(idx), {})[key] = val
    opt.load_state_dict({"state": state, "param_groups": groups})


def stop_reason(step: int, first_step: int, stop_after: int | None, elapsed: float,
                budget_s: float | None) -> str | None:
    """Why the loop ends before step `step` (None: go on): 'paused' after `stop_after` steps of this
    invocation (a resume continues), 'time budget' once `elapsed` [s] reaches `budget_s`."""
    if stop_after is not None and step - first_step >= stop_after:
        return "paused"
    if budget_s is not None and elapsed >= budget_s:
        return "time budget"
    return None


def end_run(batches, out: Path, reason: str | None, validate_and_save: Callable[[bool], dict],
            summary: dict) -> dict:
    """Close the batch iterator and save the run's end: a paused run saves `last` and `train_state`
    only; a finished one (all steps, or the time budget) also its final `model` and `summary.json`.

    validate_and_save(final) -> metrics is the loop's own validation-and-checkpoint function; `summary`
    holds the loop's fields of summary.json ('stopped_by' and 'val' are added).  Returns the metrics.
    """
    close = getattr(batches, "close", None)
    if close is not None:
        close()
    if reason == "paused":
        return validate_and_save(False)
    metrics = validate_and_save(True)
    stopped_by = "time budget" if reason == "time budget" else "steps"
    (out / "summary.json").write_text(json.dumps({**summary, "stopped_by": stopped_by, "val": metrics},
                                                 indent=2) + "\n")
    return metrics
