"""The learning data: per-vehicle episodes on disk and the loader that samples training `Batch`es from them.

Three modules: `ppuu.dataset_store` opens a dataset directory (memory-mapped arrays, metadata, splits) and
draws the samples of a batch (`SampleIndex`); `ppuu.dataset_render` renders scenes from the stored vehicle
boxes; this module assembles the samples' `Batch`es (`EpisodeDataset`) and loads them ahead in a thread
(`BatchLoader`).

`cosim.learn.dataset_build` writes a dataset directory; these modules read it with NumPy memory maps and torch
only (no cosim, no SUMO), so training runs anywhere the directory is.  Layout (all `.npy` without
pickles, plus one JSON manifest):

    manifest.json        provenance, counts, raster spec, map config, normaliser, file shapes
    episodes.npy         (E, 5) int64: slot index, vehicle id, log frame of row 0, frames n, row offset
    car_sizes.npy        (E, 2) float32: length, width [m]
    split.npy            (E,) int8: 0 train, 1 val, 2 test
    ego.npy              (E, 117, 24) uint8: the ego footprint channel of each episode
    states.npy           (N, 5) float64: rear-centre x, y [m], unit heading, speed [m/s] per frame
    actions.npy          (N, 2) float64: action at frame t (maps state t onto t+1); NaN on an episode's
                         last frame (no next state)
    costs.npy            (N, 3) float32: PPUU proximity, lane, off-road cost of each frame (absent for a
                         boxes-only build: the loader computes them from the frames it renders)
    drift.npy            (N,) float32: distance [m] of the state's rear centre from the log's (the
                         bicycle model cannot follow a sideways creep; `sample_index(max_drift=...)`)
    frames.npy           (N, 3, 117, 24) uint8: lanes, vehicles, off-road (absent for a boxes-only build)
    static_map.npy       (2, H, W) float32: the road's pre-filtered fine grid (ppuu.static_map.StaticMap)
    vehicles-<slot>-offsets.npy  (F + 1,) int64: rows of log frame first_frame + k are [o[k], o[k+1])
    vehicles-<slot>-boxes.npy    (R, 7) float32: centre x, y [m], unit heading, length, width [m],
                                 speed [m/s] (backward difference |c_t - c_{t-1}| / dt, the first
                                 frame's forward one), rows sorted by (frame, vehicle id)
    vehicles-<slot>-ids.npy      (R,) int64: the rows' vehicle ids

Episode rows are contiguous: episode e holds rows offset .. offset + n - 1, frame k of it being log frame
first + k of its slot.  Rasters rendered on the fly (`render_scenes`) use the batched renderer of
ppuu.raster on the stored vehicle boxes and static map, quantised to uint8 like the stored frames, and
equal the stored frames (the builder renders them with the same function).

Sampling follows the reference code (PPUU `get_batch_fm`): a uniformly random episode of the split with at
least n_cond + n_pred frames, then a uniformly random start t0 in [0, n - n_cond - n_pred]; context =
frames t0 .. t0 + n_cond - 1, targets the next n_pred, actions[t0 + n_cond - 1 + k] for k < n_pred.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ppuu import kinematics
from ppuu.batch import Batch
from ppuu.dataset_render import ego_centres, frame_costs, render_boxes, render_scenes
from ppuu.dataset_store import EpisodeStore, SampleIndex

TARGET_MODES = ("actual", "reference")
"""Ego poses of target frames: the logged states, or the zero-action reference trajectory from the last
context state (`ppuu.kinematics.reference_trajectory`: keep speed and heading)."""


@dataclass(frozen=True)
class ContextExamples:
    """n dataset examples, context only (issue 9's action-spread measurement)."""

    context_images: torch.Tensor
    """(n, n_cond, 3, 117, 24) float32 in [0, 1]."""
    context_states: torch.Tensor
    """(n, n_cond, 5) float32, raw."""
    ego_images: torch.Tensor
    """(n, 1, 117, 24) float32 in [0, 1]."""
    car_sizes: torch.Tensor
    """(n, 2) float32: length, width [m]."""
    actions: torch.Tensor
    """(n, 2) float32: the logged action at the last context frame (the expert's next action)."""
    index: SampleIndex
    """Where the examples come from (n_pred = 1)."""


class EpisodeDataset(EpisodeStore):
    """A dataset directory written by `cosim.learn.dataset_build` (arrays memory-mapped, read-only)."""

    def fixed_batch(self, split: str, n: int, seed: int = 0, n_cond: int = 20, n_pred: int = 20,
                    target_frames: str = "actual", images: str = "auto",
                    max_drift: float | None = None, priors: bool = False) -> Batch:
        """A deterministic batch of n samples (see `fixed_index`; priors: see `batch`)."""
        return self.batch(self.fixed_index(split, n, seed, n_cond, n_pred, max_drift), target_frames, images,
                          priors)

    # -- batch assembly -----------------------------------------------------------------------------

    def _rows(self, index: SampleIndex) -> np.ndarray:
        """(B, n_cond + n_pred) dataset rows of the samples' frames."""
        off = np.asarray(self.episodes[index.episodes, 4])
        return off[:, None] + index.starts[:, None] + np.arange(index.n_cond + index.n_pred)[None, :]

    def _log_frames(self, index: SampleIndex) -> np.ndarray:
        """(B, n_cond + n_pred) log frame ids of the samples' frames."""
        first = np.asarray(self.episodes[index.episodes, 2])
        return first[:, None] + index.starts[:, None] + np.arange(index.n_cond + index.n_pred)[None, :]

    def _stored_images(self, rows: np.ndarray) -> torch.Tensor:
        """uint8 (B, T, 3, rows, cols) copies of stored frames (contiguous rows per sample).

        Read with one positional read per sample (os.preadv into the batch's buffer) rather than through
        the memory map: a sample's 40 frames are 337 KB of one file region, and page faults on a file
        larger than the page cache read it 3-5x slower (measured: 64 cold samples 48 ms vs 145-260 ms).
        """
        if self.frames is None:
            raise ValueError(f"{self.root}: built without stored frames; use images='rendered'")
        out = np.empty((rows.shape[0], rows.shape[1], *self.frames.shape[1:]), dtype=np.uint8)
        frame_bytes = out[0, 0].nbytes
        with self._lock:
            if self._frames_fd is None:
                self._frames_fd = os.open(self.root / "frames.npy", os.O_RDONLY)
        for b in range(rows.shape[0]):
            want = out[b].nbytes
            got = os.preadv(self._frames_fd, [memoryview(out[b]).cast("B")],
                            self.frames.offset + int(rows[b, 0]) * frame_bytes)
            if got != want:
                raise OSError(f"{self.root / 'frames.npy'}: short read ({got} of {want} bytes) at row "
                              f"{int(rows[b, 0])}")
        return torch.from_numpy(out)

    def close(self) -> None:
        """Close the frames file (the memory maps close with the object)."""
        with self._lock:
            if self._frames_fd is not None:
                os.close(self._frames_fd)
                self._frames_fd = None

    def __del__(self) -> None:
        fd = getattr(self, "_frames_fd", None)
        if fd is not None:
            os.close(fd)

    def render_frames(self, index: SampleIndex, states: torch.Tensor, part: slice) -> torch.Tensor:
        """uint8 (B, k, 3, rows, cols) frames of the samples' log frames `part` (a slice of the
        n_cond + n_pred frames), the ego placed at `states` (B, k, 5) (rear centre)."""
        frames = self._log_frames(index)[:, part]
        bsz, k = frames.shape
        out = torch.empty((bsz, k, 3, self.spec.rows, self.spec.cols), dtype=torch.uint8)
        slot = np.asarray(self.episodes[index.episodes, 0])
        vid = np.asarray(self.episodes[index.episodes, 1])
        lengths = torch.from_numpy(np.asarray(self.car_sizes[index.episodes, 0], dtype=np.float64))
        for s in np.unique(slot):
            sel = np.flatnonzero(slot == s)
            st = states[sel].reshape(-1, 5)
            ln = lengths[sel].repeat_interleave(k)
            img = render_scenes(self.static_map, self.vehicles(int(s)), frames[sel].ravel(), st, ln,
                                np.repeat(vid[sel], k))
            out[sel] = img.view(len(sel), k, *img.shape[1:])
        return out

    def reference_states(self, index: SampleIndex) -> torch.Tensor:
        """(B, n_pred, 5) float64 zero-action reference trajectory from each sample's last context state."""
        rows = self._rows(index)[:, index.n_cond - 1]
        last = torch.from_numpy(np.asarray(self.states[rows]))
        zeros = torch.zeros(len(index), index.n_pred, 2, dtype=torch.float64)
        return kinematics.rollout(last, zeros)

    def batch(self, index: SampleIndex, target_frames: str = "actual", images: str = "auto",
              priors: bool = False) -> Batch:
        """The Batch of samples `index`.

        target_frames "actual": target images are centred on the logged ego states; "reference": on
        the zero-action reference trajectory from the last context state (rendered on the fly; the
        target costs are then those of the ego at the reference poses, at the reference speed), the
        target states stay the logged ones.  images "stored": frames from frames.npy; "rendered":
        every frame rendered on the fly from the stored boxes (equal to the stored ones); "auto" (the
        default): stored where the build kept frames, else rendered.  priors: also the constant-velocity
        prediction of the targets (`prior_images`, `constant_velocity`), for a model with that prior.
        """
        if target_frames not in TARGET_MODES:
            raise ValueError(f"target_frames must be one of {TARGET_MODES}, got {target_frames!r}")
        if images not in ("auto", "stored", "rendered"):
            raise ValueError(f"images must be 'auto', 'stored' or 'rendered', got {images!r}")
        if images == "auto":
            images = "stored" if self.frames is not None else "rendered"
        nc, npred = index.n_cond, index.n_pred
        rows = self._rows(index)
        states = torch.from_numpy(np.asarray(self.states[rows.ravel()]).reshape(len(index), nc + npred, 5))
        actions = torch.from_numpy(np.asarray(self.actions[rows[:, nc - 1:nc - 1 + npred].ravel()]))
        costs = (None if self.costs is None else
                 torch.from_numpy(np.asarray(self.costs[rows[:, nc:].ravel()]).reshape(len(index), npred, 3)))
        sizes = torch.from_numpy(np.asarray(self.car_sizes[index.episodes], dtype=np.float32))
        ego = torch.from_numpy(np.asarray(self.ego[index.episodes]))
        if images == "stored":
            u8 = self._stored_images(rows if target_frames == "actual" else rows[:, :nc])
        else:
            u8 = self.render_frames(index, states if target_frames == "actual" else states[:, :nc],
                                    slice(0, nc + npred if target_frames == "actual" else nc))
        if costs is None and target_frames == "actual":  # what the builder stores, on these renders
            tgt = u8[:, nc:].reshape(-1, *u8.shape[2:])
            costs = frame_costs(tgt, sizes[:, 0].repeat_interleave(npred),
                                sizes[:, 1].repeat_interleave(npred),
                                states[:, nc:, 4].reshape(-1)).view(len(index), npred, 3)
        if target_frames == "reference":
            ref = self.reference_states(index)
            tgt = self.render_frames(index, ref, slice(nc, nc + npred))
            costs = frame_costs(tgt.view(-1, *tgt.shape[2:]), sizes[:, 0].repeat_interleave(npred),
                                sizes[:, 1].repeat_interleave(npred), ref[..., 4].reshape(-1)
                                ).view(len(index), npred, 3)
            u8 = torch.cat([u8, tgt], dim=1)
        img = u8.to(torch.float32).div_(255.0)
        states = states.to(torch.float32)
        return Batch(
            context_images=img[:, :nc],
            context_states=states[:, :nc],
            actions=actions.view(len(index), npred, 2).to(torch.float32),
            target_images=img[:, nc:],
            target_states=states[:, nc:],
            ego_images=ego.to(torch.float32).div_(255.0).unsqueeze(1),
            car_sizes=sizes,
            target_costs=costs.to(torch.float32),
            prior_images=self.constant_velocity(index, target_frames) if priors else None,
        )

    def constant_velocity(self, index: SampleIndex, target_frames: str = "actual") -> torch.Tensor:
        """(B, n_pred, 3, rows, cols) float32 in [0, 1]: the constant-velocity prediction of the samples'
        target frames: every other vehicle of the last context frame keeps its speed and heading, seen
        from the same ego poses as `batch(index, target_frames)`'s targets (same rasteriser)."""
        if target_frames not in TARGET_MODES:
            raise ValueError(f"target_frames must be one of {TARGET_MODES}, got {target_frames!r}")
        nc, npred = index.n_cond, index.n_pred
        if target_frames == "actual":
            rows = self._rows(index)[:, nc:]
            poses = torch.from_numpy(np.asarray(self.states[rows.ravel()]).reshape(len(index), npred, 5))
        else:
            poses = self.reference_states(index)
        last = self._log_frames(index)[:, nc - 1]
        slot = np.asarray(self.episodes[index.episodes, 0])
        vid = np.asarray(self.episodes[index.episodes, 1])
        lengths = torch.from_numpy(np.asarray(self.car_sizes[index.episodes, 0], dtype=np.float64))
        out = torch.empty((len(index), npred, 3, self.spec.rows, self.spec.cols), dtype=torch.uint8)
        dt = kinematics.DT * torch.arange(1, npred + 1, dtype=torch.float64)
        for s in np.unique(slot):
            sel = np.flatnonzero(slot == s)
            boxes, mask = self.vehicles(int(s)).gather(last[sel], vid[sel])
            b = torch.from_numpy(boxes).to(torch.float64)[:, None].repeat(1, npred, 1, 1)  # (n, T, m, 7)
            b[..., 0:2] += (b[..., 6:7] * b[..., 2:4]) * dt[None, :, None, None]
            m = torch.from_numpy(mask)[:, None].expand(-1, npred, -1)
            p = poses[sel].reshape(-1, 5)
            c = ego_centres(p, lengths[sel].repeat_interleave(npred))
            img = render_boxes(self.static_map, c, p[:, 2:4], b.reshape(len(sel) * npred, -1, 7),
                               m.reshape(len(sel) * npred, -1))
            out[sel] = img.view(len(sel), npred, *img.shape[1:])
        return out.to(torch.float32).div_(255.0)

    def context_examples(self, split: str, n: int, seed: int = 0, n_cond: int = 20,
                         max_drift: float | None = None) -> ContextExamples:
        """n deterministic examples (context frames, states, ego image, size, the logged next action)."""
        index = self.fixed_index(split, n, seed, n_cond, 1, max_drift)
        rows = self._rows(index)[:, :n_cond]
        img = self._stored_images(rows) if self.frames is not None else self.render_frames(
            index, torch.from_numpy(np.asarray(self.states[rows.ravel()]).reshape(n, n_cond, 5)),
            slice(0, n_cond))
        return ContextExamples(
            context_images=img.to(torch.float32).div_(255.0),
            context_states=torch.from_numpy(np.asarray(self.states[rows.ravel()], dtype=np.float32)
                                            ).view(n, n_cond, 5),
            ego_images=torch.from_numpy(np.asarray(self.ego[index.episodes])).to(torch.float32).div_(255.0
                                                                                               ).unsqueeze(1),
            car_sizes=torch.from_numpy(np.asarray(self.car_sizes[index.episodes], dtype=np.float32)),
            actions=torch.from_numpy(np.asarray(self.actions[rows[:, -1]], dtype=np.float32)),
            index=index,
        )

    def loader(self, split: str, batch_size: int, n_cond: int = 20, n_pred: int = 20, seed: int = 0,
               target_frames: str = "actual", images: str = "auto", prefetch: int = 3,
               batches: int | None = None, seed_of_step: Callable[[int], int] | None = None,
               start_step: int = 0, max_drift: float | None = None,
               weighting: str = "episode", priors: bool = False) -> BatchLoader:
        """An iterator of Batches (`batches` of them, or endless) assembled by a background thread.

        Without `seed_of_step` the batches come from one torch.Generator seeded with `seed`, in order.
        With it, batch k (k = start_step, start_step + 1, ...) is drawn from a fresh generator seeded
        with seed_of_step(k), i.e. it is `batch(sample_index(split, B, Generator().manual_seed(
        seed_of_step(k)), n_cond, n_pred, max_drift), target_frames, images)`: a function of k alone,
        so a training run resumed at step k gets the batches the uninterrupted run would have.
        max_drift, weighting: see `sample_index`; priors: see `batch`."""
        return BatchLoader(self, split, batch_size, n_cond, n_pred, seed, target_frames, images, prefetch,
                           batches, seed_of_step, start_step, max_drift, weighting, priors)


class BatchLoader:
    """Batches of one split, assembled `prefetch` ahead by a daemon thread; the same seed gives the same
    sequence of batches (one torch.Generator, consumed in order by that one thread).  Use as an iterator,
    ideally in a `with` block (or call `close`)."""

    _END = object()

    def __init__(self, dataset: EpisodeDataset, split: str, batch_size: int, n_cond: int, n_pred: int,
                 seed: int, target_frames: str, images: str, prefetch: int, batches: int | None,
                 seed_of_step: Callable[[int], int] | None = None, start_step: int = 0,
                 max_drift: float | None = None, weighting: str = "episode", priors: bool = False) -> None:
        if prefetch < 1:
            raise ValueError(f"prefetch must be >= 1, got {prefetch}")
        if target_frames not in TARGET_MODES:
            raise ValueError(f"target_frames must be one of {TARGET_MODES}, got {target_frames!r}")
        dataset.sample_index(split, 1, torch.Generator().manual_seed(0), n_cond, n_pred, max_drift,
                             weighting)  # early
        self.max_drift, self.weighting = max_drift, weighting
        self.episodes = len(dataset.eligible(split, n_cond, n_pred, max_drift))
        """Episodes of the split the loader samples from (long enough for n_cond + n_pred frames)."""
        self.skipped = dataset.skipped(split, n_cond, n_pred, max_drift)
        """Episodes of the split it skips as too short."""
        self.dataset = dataset
        self.args = (split, batch_size, n_cond, n_pred)
        self.target_frames, self.images, self.priors = target_frames, images, priors
        self.generator = torch.Generator().manual_seed(seed)
        self.remaining = batches
        self.seed_of_step = seed_of_step
        self.step = start_step
        """Step of the next batch the producer draws."""
        self._queue: queue.Queue = queue.Queue(maxsize=prefetch)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ppuu-batches", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        split, bsz, nc, npred = self.args
        done = 0
        try:
            while not self._stop.is_set() and (self.remaining is None or done < self.remaining):
                g = self.generator if self.seed_of_step is None else \
                    torch.Generator().manual_seed(int(self.seed_of_step(self.step)))
                index = self.dataset.sample_index(split, bsz, g, nc, npred, self.max_drift, self.weighting)
                self.step += 1
                item = self.dataset.batch(index, self.target_frames, self.images, self.priors)
                done += 1
                while not self._stop.is_set():
                    try:
                        self._queue.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
        except BaseException as exc:  # handed to the consumer, raised there
            self._put_final(exc)
            return
        self._put_final(self._END)

    def _put_final(self, item) -> None:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def __iter__(self) -> BatchLoader:
        return self

    def __next__(self) -> Batch:
        if self._stop.is_set():
            raise StopIteration
        item = self._queue.get()
        if item is self._END:
            self.close()
            raise StopIteration
        if isinstance(item, BaseException):
            self.close()
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def __enter__(self) -> BatchLoader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_dataset(root: str | Path) -> EpisodeDataset:
    """Open a dataset directory (see the module docstring)."""
    return EpisodeDataset(root)
