"""Shared fixtures: a short recorded slot that the runtime tests run episodes on; scripts as modules."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)

RUNTIME_SLOT = "0500-0515"
RUNTIME_MINUTES = 1.5
ROOT = Path(__file__).resolve().parents[1]


def _load_script(name: str):
    """The command behind scripts/NAME.py: cosim.cli.NAME (scripts/NAME.py is a shim that runs it).  A
    script with no module there is loaded from its file, registered in sys.modules under its name
    (dataclasses defined in it look their module up there)."""
    if (ROOT / "cosim" / "cli" / f"{name}.py").is_file():
        return importlib.import_module(f"cosim.cli.{name}")
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def load_script():
    """`load_script("table2").main([...])`: a script's functions, called in-process."""
    return _load_script


@pytest.fixture(scope="session")
def slot_dir(tmp_path_factory):
    """A directory with trajectories-0500-0515.txt: 1.5 minutes of recorded SUMO traffic (seed 1)."""
    from cosim.record import record, write_recording

    out = tmp_path_factory.mktemp("slot")
    rec = record(RUNTIME_SLOT, minutes=RUNTIME_MINUTES, seed=1)
    write_recording(rec, out)
    return out


@pytest.fixture(scope="session")
def world(slot_dir):
    from cosim.runtime.world import get_world

    return get_world(slot_dir)


@pytest.fixture
def full_disk(tmp_path, monkeypatch):
    """A results file on a full disk: appends to `tmp_path/r.jsonl` fail with ENOSPC (any other path is
    written as usual), and TMPDIR is the empty `tmp_path/spare`, where a lost record is kept.  -> the
    results path."""
    import errno
    import tempfile

    import cosim.runtime.results as results

    out = tmp_path / "r.jsonl"
    real = results.append_result

    def full(path, result):
        if Path(path) == out:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, result)

    monkeypatch.setattr(results, "append_result", full)
    (tmp_path / "spare").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "spare"))
    return out

