#!/usr/bin/env python3
"""`i80-cosim dagger` from a checkout, installed or not (the command: cosim/cli/dagger.py)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cosim.cli import guarded  # noqa: E402
from cosim.cli.dagger import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(guarded(main))
