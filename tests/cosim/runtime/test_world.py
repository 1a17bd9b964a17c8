"""World: slot files, episode vehicles, tolerance of bad rows in real data."""

from __future__ import annotations

import shutil

import pytest

from cosim.runtime.world import World

SLOT = "0500-0515"


def test_a_bad_row_is_skipped_with_a_warning(slot_dir, tmp_path):
    src = slot_dir / f"trajectories-{SLOT}.txt"
    lines = src.read_text().splitlines()
    fields = lines[10].split()
    fields[8] = "-3.0"  # v_Length must be positive
    lines[10] = " ".join(fields)
    (tmp_path / f"trajectories-{SLOT}.txt").write_text("\n".join(lines) + "\n")
    world = World(tmp_path)
    with pytest.warns(UserWarning, match="skipped 1 bad rows.*v_Length"):
        log = world.log(SLOT)
    assert len(log.tracks) > 100 and len(world.episode_vehicles(SLOT)) > 10


def test_missing_slot_names_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="trajectories-0400-0415.txt"):
        World(tmp_path).log("0400-0415")


def test_pick_vehicles_is_deterministic_and_spread(slot_dir, tmp_path):
    shutil.copy(slot_dir / f"trajectories-{SLOT}.txt", tmp_path)
    a = World(tmp_path).pick_vehicles(SLOT, 5)
    b = World(tmp_path).pick_vehicles(SLOT, 5)
    ids = World(tmp_path).episode_vehicles(SLOT)
    assert a == b and a[0] == ids[0] and a[-1] == ids[-1] and len(set(a)) == 5
