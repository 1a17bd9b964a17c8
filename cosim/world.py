"""The static world an episode runs in: network, road map, renderer and the slots' logs.

Heavy to build (the static map is rasterised once, logs are parsed once), so each process keeps one per
data directory (`get_world`).
"""

from __future__ import annotations

import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from cosim import ngsim
from cosim.network import DEFAULT_NET, RoadMap
from cosim.render import EgoRenderer
from cosim.traffic.log import LogIndex
from ppuu.costs import ppuu_cost
from ppuu.observation import CONTEXT

MIN_EPISODE_FRAMES = CONTEXT + 50
"""An ego needs its context plus 5 s of log to be worth an episode."""
ENTRY_X = 30.0
"""Episode vehicles enter the study area: their first logged front x is below this [m]."""


class World:
    """Network, road map, renderer and logs (by slot)."""

    def __init__(self, data_dir: str | Path | None = None, net_file: str | Path = DEFAULT_NET) -> None:
        self.data_dir = Path(data_dir) if data_dir is not None else None
        self.net_file = Path(net_file)
        self.roadmap = RoadMap.load(self.net_file)
        self.renderer = EgoRenderer(self.roadmap)
        self.static_map = self.renderer.static_map
        self._logs: dict[str, LogIndex] = {}

    # -- logs -------------------------------------------------------------------------------------

    def slot_path(self, slot: str) -> Path:
        """The trajectories file of a slot: in `data_dir`, or the bundled recording (made on first use)."""
        if self.data_dir is not None:
            path = self.data_dir / f"trajectories-{slot}.txt"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: no trajectories file for slot {slot} in {self.data_dir}")
            return path
        from cosim.record import default_slot_path

        return default_slot_path(slot)

    def add_log(self, name: str, log: LogIndex) -> None:
        """Register a log under a slot name (scenarios build theirs in code)."""
        self._logs[name] = log

    def log(self, slot: str) -> LogIndex:
        if slot not in self._logs:
            # Real NGSIM files carry the odd bad row; an episode runner should not refuse a whole slot
            # for one, but the user must hear about it (`make_dataset.py check` gives every line).
            table = ngsim.read_ngsim(self.slot_path(slot), on_error="skip")
            if table.skipped_reasons:
                examples = "; ".join(table.skipped_examples.values())
                warnings.warn(f"{table.path}: skipped {table.skipped} bad rows {table.skipped_reasons} "
                              f"(first of each: {examples})", stacklevel=2)
            tracks = ngsim.to_tracks(table, smoothing_window=15)
            # A vehicle with frame gaps gives several segments; the episode keys vehicles by id, so keep
            # each vehicle's longest segment.
            best: dict[int, ngsim.VehicleTrack] = {}
            for t in tracks:
                if t.vehicle_id not in best or len(t) > len(best[t.vehicle_id]):
                    best[t.vehicle_id] = t
            self._logs[slot] = LogIndex(list(best.values()))
        return self._logs[slot]

    def episode_vehicles(self, slot: str) -> np.ndarray:
        """Sorted ids of the vehicles that make episodes: they enter the study area (first front x below
        ENTRY_X), are logged past the success line (so the expert can finish and the log fills the view
        until then) and have at least MIN_EPISODE_FRAMES frames."""
        from cosim.episode import SUCCESS_X

        log = self.log(slot)
        ids = [vid for vid, t in log.tracks.items()
               if len(t) >= MIN_EPISODE_FRAMES and t.front[0, 0] < ENTRY_X and t.front[-5, 0] >= SUCCESS_X]
        if not ids:
            raise ValueError(f"slot {slot}: no vehicle enters the study area with enough frames")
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


@lru_cache(maxsize=4)
def _cached(data_dir: str | None) -> World:
    return World(data_dir)


def get_world(data_dir: str | Path | None = None) -> World:
    """This process's World for a data directory (None: the bundled recording)."""
    return _cached(str(data_dir) if data_dir is not None else None)
