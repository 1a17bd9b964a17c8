"""Cloning batches from DAgger rounds (`cosim.learn.dagger`): the teacher's labels on the states the rounds
drove through, for `train_policy` with imitation steps only (`train-policy --dagger DIR`).

A round's directory holds one `episode-NNN.npz` per driven episode: frames (n_cond - 1 + S, 4, 117, 24)
uint8 (the policy's 4-channel rasters: lanes, vehicles, off-road, ego footprint), states (n_cond - 1 + S,
5) float32, labels (S, 2) float32 (the teacher's action at step s), window () = n_cond.  Sample (e, s) is
step s of episode e: context frames[s : s + n_cond], label labels[s].  Every step of every round weighs
the same.  Batch k is drawn from a generator seeded with step_seed(seed, k) alone, so a resumed run gets
the batches the uninterrupted one would have.  The validation batch is the dataset's (`val_source`): the
val split of the learning data, which no round drives.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from itertools import count
from pathlib import Path

import numpy as np
import torch

from ppuu.batch import Batch
from ppuu.train.common import FlagError, step_seed


class DaggerSource:
    """Batches of the rounds under `root` (module docstring)."""

    def __init__(self, root: str | os.PathLike, val_source, seed: int = 0) -> None:
        self.root = Path(root)
        files = sorted(self.root.glob("round-*/episode-*.npz"))
        if not files:
            raise FlagError(f"--dagger {root}: no round-*/episode-*.npz (collect a round with "
                            f"`i80-cosim dagger`)")
        self.frames, self.states, self.labels, self.sizes, self.ego = [], [], [], [], []
        windows = set()
        for f in files:
            with np.load(f, allow_pickle=False) as z:
                self.frames.append(z["frames"])
                self.states.append(z["states"])
                self.labels.append(z["labels"])
                self.sizes.append(np.array([z["length"], z["width"]], dtype=np.float32))
                windows.add(int(z["window"]))
        if len(windows) != 1:
            raise FlagError(f"--dagger {root}: episodes of different context lengths {sorted(windows)}")
        self.window = windows.pop()
        steps = np.array([len(lab) for lab in self.labels])
        self.index = np.stack([np.repeat(np.arange(len(files)), steps),
                               np.concatenate([np.arange(n) for n in steps])], axis=1)
        """(N, 2) int: (episode, step) of every sample."""
        self.val_source = val_source
        self.normaliser = val_source.normaliser
        self.seed = seed
        rounds = sorted({f.parent.name for f in files})
        self.description = {"source": "dagger", "root": str(self.root.resolve()), "seed": seed,
                            "rounds": rounds, "episodes": len(files), "samples": int(len(self.index)),
                            "val": val_source.description}

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, rows: np.ndarray, n_cond: int) -> Batch:
        """The samples `rows` of `index` as a cloning Batch (no targets: actions[:, 0] is the label)."""
        if n_cond != self.window:
            raise ValueError(f"dagger data holds windows of {self.window} frames, the policy takes {n_cond}")
        frames, states, labels, sizes = [], [], [], []
        for e, s in self.index[rows]:
            frames.append(self.frames[e][s:s + n_cond])
            states.append(self.states[e][s:s + n_cond])
            labels.append(self.labels[e][s])
            sizes.append(self.sizes[e])
        u8 = torch.from_numpy(np.stack(frames))
        img = u8.to(torch.float32).div_(255.0)
        b = len(rows)
        return Batch(context_images=img[:, :, :3].contiguous(),
                     context_states=torch.from_numpy(np.stack(states)),
                     actions=torch.from_numpy(np.stack(labels))[:, None],
                     target_images=torch.zeros(b, 0, 3, *img.shape[-2:]),
                     target_states=torch.zeros(b, 0, 5),
                     ego_images=img[:, -1, 3:4].contiguous(),
                     car_sizes=torch.from_numpy(np.stack(sizes)),
                     target_costs=torch.zeros(b, 0, 3))

    def train_batches(self, start_step: int, batch_size: int, n_cond: int, n_pred: int) -> Iterator[Batch]:
        for k in count(start_step):
            g = torch.Generator().manual_seed(step_seed(self.seed, k))
            rows = torch.randint(0, len(self.index), (batch_size,), generator=g).numpy()
            yield self.batch(rows, n_cond)

    def val_batch(self, n: int, n_cond: int, n_pred: int) -> Batch:
        return self.val_source.val_batch(n, n_cond, n_pred)
