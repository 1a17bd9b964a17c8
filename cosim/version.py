"""`code_version()`: which code made a file or record (`git describe` of the checkout, or the installed
package's version).  A bottom module, so that every layer (recordings, learning data, records,
checkpoints) stamps its outputs the same way."""

from __future__ import annotations

import subprocess
from functools import lru_cache
from pathlib import Path


@lru_cache(maxsize=1)
def code_version() -> str:
    """`git describe` of the checkout, or the package version outside git (an installed wheel: its
    site-packages is no checkout even where it lies inside one, as a venv in a repository does)."""
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return _package_version()
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"], cwd=root, capture_output=True, text=True, timeout=5
        )
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return _package_version()


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("i80-cosim")
    except PackageNotFoundError:
        return "unknown"
