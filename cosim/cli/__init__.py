"""The command line: `i80-cosim COMMAND [flags]`, one module per command (each with `main(argv) -> int`).

  i80-cosim run --controller idm --episodes 2          # = python scripts/run_cosim.py ... in a checkout
  i80-cosim COMMAND --help

`pip install .` puts `i80-cosim` on the PATH (pyproject.toml [project.scripts]); in a checkout,
scripts/NAME.py runs the same module (a shim of a few lines).  The commands build and parse their flags
before they import torch, SUMO or the episode code, so `--help` and a bad flag answer at once
(tests/test_packaging.py checks that no command's parser imports torch).
"""

from __future__ import annotations

import functools
import importlib
import logging
import sys
from collections.abc import Callable

from cosim.errors import EXIT_INTERRUPTED

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("run_cosim", "run episodes of a controller on I-80 in SUMO (the main job)"),
    "evaluate": ("evaluate", "crash-rate tables over controllers x traffic modes x egos"),
    "table1": ("table1", "the paper's Table 1: ego methods x traffic on the test egos, over the seeds"),
    "table2": ("table2", "the paper's Table 2: ms per step and the action spread across seeds"),
    "make-dataset": ("make_dataset", "record slots, check NGSIM files, learning episodes, test egos, nets"),
    "train-forward-model": ("train_forward_model", "train a forward model (CFM, CFM-KM, DFM-KM)"),
    "train-policy": ("train_policy", "train a policy through a frozen forward model"),
    "campaign": ("campaign", "continue training runs for a wall-clock budget; the ledger; ship the best"),
    "dagger": ("dagger", "collect a DAgger round: a planner labels the states a policy drives into"),
    "plot-training": ("plot_training", "loss curves of training runs (log.csv / val.csv) as an image"),
    "bench": ("bench", "performance figures of the co-simulation"),
    "forward-model-quality": ("forward_model_quality", "forward models' prediction error on the val split"),
    "policy-crash-table": ("policy_crash_table", "crash-rate rows of the policies, mean +- std over seeds"),
    "ship-forward-model": ("ship_forward_model", "ship a trained forward model as package data (checkout)"),
    "sb3-ppo-demo": ("sb3_ppo_demo", "a few minutes of stable-baselines3 PPO on cosim/I80-v0 (docs/rl.md)"),
}
"""Command -> (module of cosim.cli, one line of help).  The module of `run` is run_cosim, after the
script it was (scripts/run_cosim.py)."""


def command_module(name: str):
    """The module of command `name` (cosim.cli.run_cosim for 'run'), imported."""
    return importlib.import_module(f"cosim.cli.{COMMANDS[name][0]}")


LIBRARY_LOGGERS = ("cosim", "ppuu")
"""The library's loggers (each module logs on `logging.getLogger(__name__)`; a library user silences or
redirects them as any other: `logging.getLogger("cosim").setLevel(logging.WARNING)`)."""


class _TqdmHandler(logging.Handler):
    """Writes records to stderr through `tqdm.write`, above any progress bar instead of through it."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # pragma: no cover - logging's own contract: never raise from emit
            self.handleError(record)


def configure_logging(level: int = logging.INFO) -> None:
    """The command line's handler: the library's INFO and above as plain lines on stderr (what a command
    printed before the library logged), once per process."""
    for name in LIBRARY_LOGGERS:
        log = logging.getLogger(name)
        if not any(isinstance(h, _TqdmHandler) for h in log.handlers):
            handler = _TqdmHandler()
            handler.setFormatter(logging.Formatter("%(message)s"))
            log.addHandler(handler)
        log.setLevel(level)


def guarded(main: Callable[..., int], argv=None) -> int:
    """`main(argv)`'s exit status, an interrupt or a batch's unwritable record as one line (the rules of
    `cosim.eval.evaluate.main_exit`, which this applies without importing cosim.eval.evaluate first: a command
    that ran a batch has imported it).  Configures the library's logging first (`configure_logging`)."""
    configure_logging()
    try:
        return main(argv)
    except BaseException as exc:
        evaluate = sys.modules.get("cosim.eval.evaluate")
        if evaluate is not None:
            return evaluate.main_exit(functools.partial(_reraise, exc))
        if isinstance(exc, KeyboardInterrupt):
            print("interrupted", file=sys.stderr, flush=True)
            return EXIT_INTERRUPTED
        raise


def _reraise(exc: BaseException, argv=None) -> int:
    raise exc


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return ("usage: i80-cosim COMMAND [flags]   (i80-cosim COMMAND --help: its flags)\n\n"
            "SUMO co-simulation of NGSIM I-80 (Sobal et al., 2022).  Commands:\n" + "\n".join(lines))


def main(argv=None) -> int:
    """`i80-cosim COMMAND [flags]`: the command's own `main(flags)` under `guarded`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, flags = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}; available: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = command_module(name)
    prog, sys.argv[0] = sys.argv[0], f"i80-cosim {name}"  # argparse's usage line names the command
    try:
        return guarded(module.main, flags)
    finally:
        sys.argv[0] = prog
