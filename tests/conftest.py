"""Shared fixtures: a short recorded slot that the runtime tests run episodes on."""

from __future__ import annotations

import pytest
import torch

torch.set_num_threads(1)

RUNTIME_SLOT = "0500-0515"
RUNTIME_MINUTES = 1.5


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
    from cosim.world import get_world

    return get_world(slot_dir)
