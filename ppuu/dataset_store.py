"""A dataset directory opened read-only, short of its images: the memory-mapped arrays, their metadata,
the splits and the samples (episode, start) a batch is drawn as.

`EpisodeStore` reads what `cosim.learn.dataset_build` writes (the layout and the sampling rule: ppuu.dataset's
docstring); `ppuu.dataset.EpisodeDataset` extends it with the assembly of the samples' `Batch`es.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ppuu.batch import Normaliser
from ppuu.dataset_render import SlotVehicles
from ppuu.raster_spec import RasterSpec
from ppuu.static_map import MapConfig, StaticMap

FORMAT = "i80-cosim-episodes"
"""manifest["format"] of a dataset directory."""
FORMAT_VERSION = 1
"""manifest["version"]: bumped when the layout changes."""
SPLITS = ("train", "val", "test")
"""Split names, in the order of their codes in split.npy."""
WEIGHTINGS = ("episode", "window")
"""How `EpisodeDataset.sample_index` weighs the windows it draws: per episode (PPUU) or per window."""
EPISODE_COLUMNS = ("slot", "vehicle_id", "first_frame", "frames", "offset")
"""Columns of episodes.npy."""


@dataclass(frozen=True)
class SampleIndex:
    """Which samples a batch holds: episode e, start t0 (frame t0 of the episode is context frame 0)."""

    episodes: np.ndarray
    """(B,) int64 episode indices (rows of episodes.npy)."""
    starts: np.ndarray
    """(B,) int64 first context frame within the episode."""
    n_cond: int
    """Context frames."""
    n_pred: int
    """Target frames (and actions)."""

    def __len__(self) -> int:
        return len(self.episodes)


class EpisodeStore:
    """A dataset directory written by `cosim.learn.dataset_build` (arrays memory-mapped, read-only): its
    metadata, splits and sample indices, no images (`ppuu.dataset.EpisodeDataset` adds them)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        path = self.root / "manifest.json"
        try:
            self.manifest = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no dataset manifest (build one with "
                                    f"`scripts/make_dataset.py episodes`)") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from None
        if self.manifest.get("format") != FORMAT or self.manifest.get("version") != FORMAT_VERSION:
            raise ValueError(f"{path}: format {self.manifest.get('format')!r} version "
                             f"{self.manifest.get('version')!r}, expected {FORMAT!r} "
                             f"version {FORMAT_VERSION}")
        self.normaliser = Normaliser.from_dict(self.manifest["normaliser"])
        self.slots: list[str] = list(self.manifest["slots"])
        self.spec = RasterSpec(**self.manifest["raster_spec"])
        self.episodes = self._load("episodes")
        self.car_sizes = self._load("car_sizes")
        self.split_codes = self._load("split")
        self.ego = self._load("ego")
        self.states = self._load("states")
        self.actions = self._load("actions")
        # A boxes-only build stores no costs either: they are read off the frames rendered per batch.
        self.costs = self._load("costs") if (self.root / "costs.npy").is_file() else None
        self.frames = self._load("frames") if (self.root / "frames.npy").is_file() else None
        self._static_map: StaticMap | None = None
        self._vehicles: dict[int, SlotVehicles] = {}
        self._lock = threading.Lock()
        self._frames_fd: int | None = None
        self._drift: np.ndarray | None = None
        self._pools: dict = {}

    def _load(self, name: str) -> np.ndarray:
        path = self.root / f"{name}.npy"
        try:
            return np.load(path, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: missing from the dataset") from None

    # -- metadata ----------------------------------------------------------------------------------

    def __len__(self) -> int:
        """Number of episodes."""
        return len(self.episodes)

    @property
    def n_frames(self) -> int:
        return len(self.states)

    def split(self, name: str) -> np.ndarray:
        """Episode indices (sorted) of split "train", "val" or "test"."""
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}; available: {', '.join(SPLITS)}")
        return np.flatnonzero(np.asarray(self.split_codes) == SPLITS.index(name))

    def eligible(self, split: str, n_cond: int, n_pred: int, max_drift: float | None = None) -> np.ndarray:
        """Episodes of a split long enough for a sample of n_cond + n_pred frames (with `max_drift`: that
        have at least one window of that many frames whose drift stays within max_drift)."""
        if max_drift is not None:
            return self._drift_pool(split, n_cond + n_pred, max_drift)[0]
        idx = self.split(split)
        return idx[np.asarray(self.episodes[idx, 3]) >= n_cond + n_pred]

    def skipped(self, split: str, n_cond: int, n_pred: int, max_drift: float | None = None) -> int:
        """Episodes of a split the loader skips: too short for n_cond + n_pred frames (or without a window
        within `max_drift`)."""
        return len(self.split(split)) - len(self.eligible(split, n_cond, n_pred, max_drift))

    @property
    def drift(self) -> np.ndarray:
        """(N,) float32 distance [m] of each stored state's rear centre from the log's (drift.npy)."""
        with self._lock:
            if self._drift is None:
                if not (self.root / "drift.npy").is_file():
                    raise FileNotFoundError(f"{self.root / 'drift.npy'}: missing (built before the builder "
                                            "stored it: run cosim.learn.dataset_build.add_drift on the "
                                            "dataset)")
                self._drift = self._load("drift")
            return self._drift

    def _drift_pool(self, split: str, frames: int, max_drift: float):
        """(episodes (k,), counts (k,), first (k,), starts (S,)): the split's episodes with windows of
        `frames` frames whose drift is <= max_drift everywhere; episode i's allowed starts are
        starts[first[i] : first[i] + counts[i]] (offsets within the episode, ascending)."""
        key = (split, frames, float(max_drift))
        with self._lock:
            cached = self._pools.get(key)
        if cached is not None:
            return cached
        idx = self.split(split)
        table = np.asarray(self.episodes[idx])
        idx, table = idx[table[:, 3] >= frames], table[table[:, 3] >= frames]
        bad = np.r_[0, np.cumsum(np.asarray(self.drift) > max_drift)]
        room = table[:, 3] - frames + 1
        ep_of = np.repeat(np.arange(len(idx)), room)
        start_in_ep = np.arange(len(ep_of)) - np.repeat(np.r_[0, np.cumsum(room)[:-1]], room)
        rows = table[ep_of, 4] + start_in_ep
        ok = bad[rows + frames] == bad[rows]
        counts_all = np.bincount(ep_of[ok], minlength=len(idx))
        keep = counts_all > 0
        counts = counts_all[keep]
        pool = (idx[keep], counts, np.r_[0, np.cumsum(counts)[:-1]].astype(np.int64),
                start_in_ep[ok].astype(np.int64))
        with self._lock:
            self._pools[key] = pool
        return pool

    def episode(self, e: int) -> dict:
        """One episode's identity: slot, vehicle id, first log frame, frames, row offset, size."""
        s, vid, first, n, off = (int(v) for v in self.episodes[e])
        length, width = (float(v) for v in self.car_sizes[e])
        return {"slot": self.slots[s], "vehicle_id": vid, "first_frame": first, "frames": n, "offset": off,
                "length": length, "width": width}

    @property
    def static_map(self) -> StaticMap:
        """The road's StaticMap, rebuilt from the stored arrays (no cosim needed)."""
        with self._lock:
            if self._static_map is None:
                m = self.manifest["static_map"]
                channels = torch.from_numpy(np.load(self.root / "static_map.npy", allow_pickle=False))
                self._static_map = StaticMap(channels, tuple(m["origin"]), m["cell"], self.spec,
                                             MapConfig(**m["config"]))
            return self._static_map

    def vehicles(self, slot: int) -> SlotVehicles:
        """The stored vehicle boxes of slot index `slot`."""
        with self._lock:
            if slot not in self._vehicles:
                name = self.slots[slot]
                off = self._load(f"vehicles-{name}-offsets")
                self._vehicles[slot] = SlotVehicles(
                    int(self.manifest["vehicle_tables"][name]["first_frame"]), np.asarray(off),
                    self._load(f"vehicles-{name}-boxes"), self._load(f"vehicles-{name}-ids"))
            return self._vehicles[slot]

    # -- sampling ---------------------------------------------------------------------------------

    def sample_index(self, split: str, batch_size: int, generator: torch.Generator, n_cond: int = 20,
                     n_pred: int = 20, max_drift: float | None = None,
                     weighting: str = "episode") -> SampleIndex:
        """B random (episode, start) pairs of a split, drawn from `generator`.

        max_drift [m]: only windows whose states all lie within this distance of the log's positions
        (drift.npy; see `cosim.learn.log_episodes.state_drift`).  None: every window (PPUU).
        weighting: "episode" (PPUU): a uniform episode among those with an allowed window, then a uniform
        start among its allowed ones; "window": a uniform window of all the allowed ones (an episode
        with probability proportional to its allowed windows), so the long jam episodes, where most
        closed-loop failures happen, weigh by their frames instead of as one short episode each."""
        if n_cond < 1 or n_pred < 1 or batch_size < 1:
            raise ValueError(f"n_cond, n_pred and batch_size must be >= 1, got {n_cond}, {n_pred}, "
                             f"{batch_size}")
        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        frames = n_cond + n_pred
        if weighting == "window":
            return self._window_uniform_index(split, batch_size, generator, n_cond, n_pred, max_drift)
        if max_drift is None:
            pool = self.eligible(split, n_cond, n_pred)
        else:
            pool, counts, first, allowed = self._drift_pool(split, frames, max_drift)
        if len(pool) == 0:
            within = "" if max_drift is None else f" within a drift of {max_drift} m"
            raise ValueError(f"split {split!r} has no episode of at least {frames} frames{within}")
        pick = torch.randint(0, len(pool), (batch_size,), generator=generator).numpy()
        episodes = pool[pick]
        u = torch.rand(batch_size, generator=generator, dtype=torch.float64).numpy()
        if max_drift is None:
            room = np.asarray(self.episodes[episodes, 3]) - frames + 1
            starts = np.minimum((u * room).astype(np.int64), room - 1)
        else:
            j = np.minimum((u * counts[pick]).astype(np.int64), counts[pick] - 1)
            starts = allowed[first[pick] + j]
        return SampleIndex(episodes.astype(np.int64), starts, n_cond, n_pred)

    def _window_uniform_index(self, split: str, batch_size: int, generator: torch.Generator, n_cond: int,
                              n_pred: int, max_drift: float | None) -> SampleIndex:
        frames = n_cond + n_pred
        if max_drift is None:
            pool = self.eligible(split, n_cond, n_pred)
            counts = np.asarray(self.episodes[pool, 3]) - frames + 1
            first = allowed = None
        else:
            pool, counts, first, allowed = self._drift_pool(split, frames, max_drift)
        if len(pool) == 0:
            raise ValueError(f"split {split!r} has no window of {frames} frames"
                             + ("" if max_drift is None else f" within a drift of {max_drift} m"))
        weights = torch.from_numpy(np.asarray(counts, dtype=np.float64))
        pick = torch.multinomial(weights, batch_size, replacement=True, generator=generator).numpy()
        u = torch.rand(batch_size, generator=generator, dtype=torch.float64).numpy()
        j = np.minimum((u * counts[pick]).astype(np.int64), counts[pick] - 1)
        starts = j if allowed is None else allowed[first[pick] + j]
        return SampleIndex(pool[pick].astype(np.int64), np.asarray(starts, dtype=np.int64), n_cond, n_pred)

    def fixed_index(self, split: str, n: int, seed: int = 0, n_cond: int = 20,
                    n_pred: int = 20, max_drift: float | None = None) -> SampleIndex:
        """The same n samples for the same (split, n, seed, n_cond, n_pred, max_drift): validation."""
        g = torch.Generator().manual_seed(seed)
        return self.sample_index(split, n, g, n_cond, n_pred, max_drift)
