"""The logged world: DFM-KM PL trained against the recorded future instead of a learned forward model.

The decoupling of the paper taken at its word.  In replay traffic the other cars do not depend on the
ego, so the log's next T frames *are* a perfect decoupled world model: at every unroll step the logged
other cars of that frame are rendered around the policy's own (detached) kinematic pose, with the same
batched renderer the co-simulation's observations use.  The policy therefore sees in training the frames
it sees in closed loop, including its own drift toward the road edge, which the reference-centred frames
of `ppuu.train.mpur`'s dfm-km-pl never show it.

The cost is C^km (`ppuu.costs.km_cost`) with the frames' centre equal to the detached KM pose: its
masks move with the non-detached KM states, so the gradient reaches the policy through the kinematic
model only (as in DFM-KM MPC), with no learned model in the loop.  A behaviour-cloning anchor on the
first action (`anchor_weight`) keeps the policy near the log's speed while the proximity term cannot yet
keep gaps: without it the logged followers, which never react, run into a policy that drifts slower
(the prototype of issue 18: off-road 40 % -> 0 %, failures 73 % -> 33 % with the anchor, 53 % without).

Samples are drawn frame-uniformly (an episode with probability proportional to its number of windows,
so long jam episodes weigh what their frames weigh) among windows whose logged states stay within
`max_drift` of the log (`ppuu.dataset.EpisodeDataset.sample_index`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from ppuu.batch import Batch
from ppuu.dataset import EpisodeDataset
from ppuu.dataset_render import ego_centres, render_boxes
from ppuu.dataset_store import SampleIndex
from ppuu.train.common import step_seed


class LoggedScenes:
    """The logged other cars of a batch's T target frames, rendered around any ego pose on demand.

    The boxes are gathered once per batch (NumPy, per slot) into padded (B, T, m, 7) tensors, so a step
    of the unroll costs one batched render of B frames.
    """

    def __init__(self, dataset: EpisodeDataset, index: SampleIndex, boxes: torch.Tensor, mask: torch.Tensor,
                 lengths: torch.Tensor) -> None:
        self.dataset = dataset
        self.index = index
        self.boxes = boxes
        """(B, T, m, 7) float32 boxes of the other cars of each target frame (ppuu.dataset layout)."""
        self.mask = mask
        """(B, T, m) bool: real boxes (not padding, not the ego itself)."""
        self.lengths = lengths
        """(B,) float64 ego lengths [m] (the rear-centre state -> raster centre offset)."""

    @staticmethod
    def of(dataset: EpisodeDataset, index: SampleIndex) -> LoggedScenes:
        nc, T = index.n_cond, index.n_pred
        frames = dataset._log_frames(index)[:, nc:nc + T]  # (B, T) log frame ids
        b = len(index)
        slot = np.asarray(dataset.episodes[index.episodes, 0])
        vid = np.asarray(dataset.episodes[index.episodes, 1])
        parts: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for s in np.unique(slot):
            sel = np.flatnonzero(slot == s)
            bx, mk = dataset.vehicles(int(s)).gather(frames[sel].ravel(), np.repeat(vid[sel], T))
            parts[int(s)] = (sel, bx.reshape(len(sel), T, -1, 7), mk.reshape(len(sel), T, -1))
        m = max(p[1].shape[2] for p in parts.values())
        boxes = np.zeros((b, T, m, 7), dtype=np.float32)
        mask = np.zeros((b, T, m), dtype=bool)
        for sel, bx, mk in parts.values():
            boxes[sel, :, :bx.shape[2]] = bx
            mask[sel, :, :mk.shape[2]] = mk
        lengths = torch.from_numpy(np.asarray(dataset.car_sizes[index.episodes, 0], dtype=np.float64))
        return LoggedScenes(dataset, index, torch.from_numpy(boxes), torch.from_numpy(mask), lengths)

    def __len__(self) -> int:
        return self.boxes.shape[0]

    def subset(self, part: slice) -> LoggedScenes:
        idx = SampleIndex(self.index.episodes[part], self.index.starts[part], self.index.n_cond,
                          self.index.n_pred)
        return LoggedScenes(self.dataset, idx, self.boxes[part], self.mask[part], self.lengths[part])

    @torch.no_grad()
    def render(self, t: int, states: torch.Tensor) -> torch.Tensor:
        """float32 (B, 3, rows, cols) in [0, 1]: target frame t of every sample seen from the ego states
        (B, 5) (rear centre; detached here), quantised to uint8 first as the co-simulation's frames are."""
        s = states.detach().to(torch.float64).cpu()
        u8 = render_boxes(self.dataset.static_map, ego_centres(s, self.lengths), s[:, 2:4],
                          self.boxes[:, t], self.mask[:, t])
        return u8.to(states.device).to(torch.float32).div_(255.0)


@dataclass
class LoggedBatch:
    """A training `Batch` (its context only is used) with the logged scenes of its T target frames."""

    batch: Batch
    scenes: LoggedScenes

    def __len__(self) -> int:
        return len(self.batch)

    def to(self, device: torch.device | str) -> LoggedBatch:
        return LoggedBatch(self.batch.to(device), self.scenes)

    def subset(self, part: slice) -> LoggedBatch:
        return LoggedBatch(self.batch.subset(part), self.scenes.subset(part))


def frame_uniform_index(dataset: EpisodeDataset, split: str, batch_size: int, generator: torch.Generator,
                        n_cond: int, n_pred: int, max_drift: float | None) -> SampleIndex:
    """B (episode, start) pairs, uniform over the split's windows rather than its episodes
    (`EpisodeDataset.sample_index` with weighting="window")."""
    return dataset.sample_index(split, batch_size, generator, n_cond, n_pred, max_drift, weighting="window")


class LoggedWorldSource:
    """Batches for logged-world training from a dataset directory (boxes-only builds suffice: every
    frame is rendered on the fly).  Batch k is a function of (seed, k) alone, as `DatasetSource`'s."""

    def __init__(self, dataset: EpisodeDataset, seed: int = 0, val_seed: int = 0,
                 max_drift: float | None = 0.5, frame_uniform: bool = True) -> None:
        self.dataset = dataset
        self.normaliser = dataset.normaliser
        self.seed, self.val_seed = seed, val_seed
        self.max_drift, self.frame_uniform = max_drift, frame_uniform
        man = dataset.manifest
        self.description = {"source": "logged-world", "root": str(dataset.root.resolve()), "seed": seed,
                            "val_seed": val_seed, "max_drift": max_drift, "frame_uniform": frame_uniform,
                            "slots": list(man.get("slots", [])), "code_version": man.get("code_version"),
                            "episodes": len(dataset)}

    def _index(self, split: str, n: int, generator: torch.Generator, n_cond: int, n_pred: int) -> SampleIndex:
        if self.frame_uniform:
            return frame_uniform_index(self.dataset, split, n, generator, n_cond, n_pred, self.max_drift)
        return self.dataset.sample_index(split, n, generator, n_cond, n_pred, self.max_drift)

    def batch_of(self, index: SampleIndex) -> LoggedBatch:
        # The context is rendered at the logged states (what the controller sees before it takes over);
        # no target frame is rendered here: the unroll renders them at the policy's own poses.
        nc = index.n_cond
        ctx_only = SampleIndex(index.episodes, index.starts, nc, 1)
        batch = self.dataset.batch(ctx_only, images="rendered" if self.dataset.frames is None else "stored")
        return LoggedBatch(_with_actions(self.dataset, batch, index), LoggedScenes.of(self.dataset, index))

    def train_batches(self, start_step: int, batch_size: int, n_cond: int,
                      n_pred: int) -> Iterator[LoggedBatch]:
        step = start_step
        while True:
            g = torch.Generator().manual_seed(step_seed(self.seed, step))
            yield self.batch_of(self._index("train", batch_size, g, n_cond, n_pred))
            step += 1

    def val_batch(self, n: int, n_cond: int, n_pred: int) -> LoggedBatch:
        g = torch.Generator().manual_seed(self.val_seed)
        return self.batch_of(self._index("val", n, g, n_cond, n_pred))


def _with_actions(dataset: EpisodeDataset, batch: Batch, index: SampleIndex) -> Batch:
    """The context batch with the logged actions and states of all T target steps (the anchor uses the
    first action; the logged states are kept for diagnostics: how far the policy drifts from the log)."""
    nc, T = index.n_cond, index.n_pred
    rows = dataset._rows(index)
    states = torch.from_numpy(np.asarray(dataset.states[rows[:, nc:].ravel()]).reshape(len(index), T, 5))
    actions = torch.from_numpy(np.asarray(dataset.actions[rows[:, nc - 1:nc - 1 + T].ravel()]))
    return Batch(context_images=batch.context_images, context_states=batch.context_states,
                 actions=actions.view(len(index), T, 2).to(torch.float32),
                 target_images=batch.target_images[:, :0], target_states=states.to(torch.float32),
                 ego_images=batch.ego_images, car_sizes=batch.car_sizes,
                 target_costs=batch.target_costs[:, :0])

