"""The static world an episode runs in: network, road map, renderer and the slots' logs.

Heavy to build (the static map is rasterised once, logs are parsed once), so each process keeps one per
data directory (`get_world`).
"""

from __future__ import annotations

import hashlib
import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from cosim import ngsim
from cosim.errors import InputError
from cosim.sim.network import DEFAULT_NET, RoadMap
from cosim.sim.render import EgoRenderer
from cosim.sim.traffic.log import LogIndex
from ppuu.costs import ppuu_cost
from ppuu.observation import CONTEXT

MIN_EPISODE_FRAMES = CONTEXT + 50
"""An ego needs its context plus 5 s of log to be worth an episode."""
ENTRY_X = 30.0
"""Episode vehicles enter the study area: their first logged front x is below this [m]."""
SMOOTHING_WINDOW = 15
"""Rolling-mean window of the logged positions [frames] (PPUU's)."""


class SlotFileMissing(InputError, FileNotFoundError):
    """A data directory without the trajectories file of a slot."""


class World:
    """Network, road map, renderer and logs (by slot)."""

    def __init__(self, data_dir: str | Path | None = None, net_file: str | Path = DEFAULT_NET) -> None:
        self.data_dir = Path(data_dir) if data_dir is not None else None
        self.net_file = Path(net_file)
        self.roadmap = RoadMap.load(self.net_file)
        self.renderer = EgoRenderer(self.roadmap)
        self.static_map = self.renderer.static_map
        self._logs: dict[str, LogIndex] = {}
        self._hashes: dict[str, str] = {}  # slot -> sha256 of its trajectories (or of an added log)
        self._read: set[str] = set()  # slots whose log was read from a file

    # -- logs -------------------------------------------------------------------------------------

    def slot_path(self, slot: str) -> Path:
        """The trajectories file of a slot: in `data_dir`, or the bundled recording (made on first use)."""
        if self.data_dir is not None:
            path = self.data_dir / f"trajectories-{slot}.txt"
            if not path.is_file():
                raise SlotFileMissing(f"{path}: no trajectories file for slot {slot} in {self.data_dir}")
            return path
        from cosim.record import default_slot_path

        return default_slot_path(slot)

    # -- data identity (what an EpisodeKey's data_hash / net_hash hold) -----------------------------

    def slot_sha256(self, slot: str) -> str:
        """sha256 (64 hex digits) of the slot's trajectories file, computed once per process and checked
        against the sha256 in the recording's sidecar where there is one (`InputError` if they differ:
        a truncated or edited recording).  For a log added with `add_log`, the hash given there or one
        of its tracks' contents."""
        if slot not in self._hashes:
            from cosim.record import verified_sha256

            path = self.slot_path(slot)
            try:
                self._hashes[slot] = verified_sha256(path)
            except OSError as exc:  # unreadable (permissions, I/O error): bad input, not a traceback
                raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
        return self._hashes[slot]

    def net_sha256(self) -> str:
        """sha256 (64 hex digits) of the SUMO net file the world (and every episode in it) runs on."""
        from cosim.record import file_sha256

        return file_sha256(self.net_file)

    def identity(self, slot: str) -> dict[str, str]:
        """The data-identity fields of an `EpisodeKey` for an episode in `slot` of this world:
        {"data_hash": ..., "net_hash": ...} (HASH_DIGITS hex digits of `slot_sha256` and `net_sha256`).
        `cosim.runtime.keys.episode_key` puts them into every key it makes; for a key built earlier,
        `dataclasses.replace(key, **world.identity(key.slot))`."""
        from cosim.runtime.results import HASH_DIGITS

        return {"data_hash": self.slot_sha256(slot)[:HASH_DIGITS],
                "net_hash": self.net_sha256()[:HASH_DIGITS]}

    def check_key(self, key) -> None:
        """Raise `InputError` unless the key's data_hash and net_hash are this world's for its slot (an
        empty hash is a mismatch: the key does not say what data it ran on)."""
        want = self.identity(key.slot)
        for name, value in want.items():
            have = getattr(key, name)
            if have != value:
                raise InputError(f"episode key {key.id()}: {name} {have!r} is not the world's {value!r} "
                                 f"(slot {key.slot}: {self._slot_source(key.slot)}, net {self.net_file})")

    def _slot_source(self, slot: str) -> str:
        return "added log" if slot in self._logs and slot not in self._read else str(self.slot_path(slot))

    # -- logs -------------------------------------------------------------------------------------

    def add_log(self, name: str, log: LogIndex, sha256: str | None = None) -> None:
        """Register a log under a slot name (scenarios build theirs in code).  sha256: its identity in
        episode keys (default: a hash of the tracks' contents, so different logs never share keys)."""
        self._logs[name] = log
        self._read.discard(name)
        self._hashes[name] = sha256 if sha256 is not None else _log_sha256(log)

    def log(self, slot: str) -> LogIndex:
        if slot not in self._logs:
            path = self.slot_path(slot)
            self.slot_sha256(slot)  # a recording cut short fails here, before a warning about its last row
            # Real NGSIM files carry the odd bad row; an episode runner should not refuse a whole slot
            # for one, but the user must hear about it (`make_dataset.py check` gives every line).
            # Rows that contradict each other (two recordings in one file) are refused here as by `check`.
            table = ngsim.read_ngsim(path, on_error="skip")
            tracks = ngsim.to_tracks(table, smoothing_window=SMOOTHING_WINDOW)
            # A short gap (a dropped bad row) is filled; a longer one (an id reused for a later vehicle)
            # leaves pieces that are vehicles of their own, under ids of their own (`separate_vehicles`),
            # so that no logged car is missing from the traffic.
            try:
                tracks = ngsim.separate_vehicles(tracks)
            except ValueError as exc:
                raise InputError(f"{path}: {exc}") from None
            if table.skipped_reasons:
                examples = "; ".join(table.skipped_examples.values())
                filled = sum(int(t.filled.sum()) for t in tracks)
                pieces = sum(1 for t in tracks if t.segment > 0)
                warnings.warn(f"{table.path}: skipped {table.skipped} bad rows {table.skipped_reasons}; "
                              f"{filled} missing frames interpolated, {pieces} track pieces after a gap "
                              f"replayed as separate vehicles (id + k * {ngsim.SEGMENT_ID_STRIDE}) "
                              f"(first of each: {examples})", stacklevel=2)
            if not tracks:
                raise InputError(f"{path}: no vehicle has {SMOOTHING_WINDOW + 1} consecutive frames "
                                 f"({table.n_rows} rows of {table.n_vehicles} vehicles)")
            self._logs[slot] = LogIndex(tracks)
            self._read.add(slot)
        return self._logs[slot]

    def episode_vehicles(self, slot: str) -> np.ndarray:
        """Sorted ids of the vehicles that make episodes: they enter the study area (first front x below
        ENTRY_X), are logged past the success line (so the expert can finish and the log fills the view
        until then) and have at least MIN_EPISODE_FRAMES frames."""
        from cosim.runtime.episode import SUCCESS_X

        log = self.log(slot)
        ids = [vid for vid, t in log.tracks.items()
               if len(t) >= MIN_EPISODE_FRAMES and t.front[0, 0] < ENTRY_X and t.front[-5, 0] >= SUCCESS_X]
        if not ids:
            raise InputError(f"{self._slot_source(slot)}: no vehicle of slot {slot} enters the study area "
                             f"(front x < {ENTRY_X} m) with {MIN_EPISODE_FRAMES} frames and reaches "
                             f"x = {SUCCESS_X} m")
        return np.array(sorted(ids), dtype=np.int64)

    def pick_vehicles(self, slot: str, n: int) -> list[int]:
        """n episode vehicles spread evenly over the slot (deterministic)."""
        ids = self.episode_vehicles(slot)
        if n >= len(ids):
            return ids.tolist()
        idx = np.linspace(0, len(ids) - 1, n).round().astype(int)
        return ids[idx].tolist()

    # -- per-step helpers -------------------------------------------------------------------------

    def step_costs(self, rasters: np.ndarray, length: float, width: float, speeds: np.ndarray) -> dict:
        """PPUU proximity, lane and off-road costs (k,) of k ego rasters (k, 4, 117, 24) uint8 of one ego
        at speeds (k,) [m/s]."""
        frames = torch.from_numpy(np.ascontiguousarray(rasters[:, :3])).to(torch.float32).div_(255.0)
        c = ppuu_cost(frames, torch.tensor(float(length)), torch.tensor(float(width)),
                      torch.from_numpy(np.asarray(speeds, dtype=np.float32)))
        return {k: v.numpy().astype(np.float64) for k, v in c.items()}

    def lane_frame(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lateral offset (n,) [m, + left] from the lane centre and the lane's unit direction (n, 2)."""
        return self.roadmap.lane_frame(points)


def _log_sha256(log: LogIndex) -> str:
    """sha256 of what a log holds: ids, frames, positions, headings, speeds and sizes of every track."""
    h = hashlib.sha256()
    for vid in sorted(log.tracks):
        t = log.tracks[vid]
        h.update(np.array([vid, len(t), t.length, t.width], dtype=np.float64).tobytes())
        for a in (t.frames, t.front, t.heading, t.speed):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@lru_cache(maxsize=4)
def _cached(data_dir: str | None) -> World:
    return World(data_dir)


def get_world(data_dir: str | Path | None = None) -> World:
    """This process's World for a data directory (None: the bundled recording)."""
    return _cached(str(data_dir) if data_dir is not None else None)
