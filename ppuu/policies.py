"""The learned-policy controllers `cfm-pl`, `cfm-km-pl` and `dfm-km-pl` (docs/policies.md).

Each wraps a policy checkpoint (ppuu.models.policy): `--controller cfm-km-pl@PATH`, or without a path
the shipped seed-1 checkpoint (ppuu/assets/policy/METHOD-cpu-s1).  Batched: one `act` drives all n agents
of the observation (the ego, or ~150 traffic vehicles) in one forward pass.

*Feature cache.*  A per-frame policy (the cpu preset) encodes each 4-channel frame by itself, so a
controller called every step needs to encode only the newest frame of each agent: it keeps, per agent
id, the features of its last window and the newest raw frame.  An agent whose window is its previous
window shifted by one (checked: the second-to-last frame is bit-equal to the frame cached last step) gets
one new frame encoded; any other agent (new, reset, or a window that does not continue) is encoded from
scratch.  The actions equal those of the uncached forward pass up to float rounding (tested).

Helpers for checkpoints shared by the policy tools: `resolve_fm` (a path or a shipped forward model's
name) and the *check batch* (`save_check_batch` / `load_check_batch`): a few fixed val-split contexts
shipped with the policies, on which each shipped checkpoint's recorded metric is reproduced without the
dataset.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ppuu import checkpoints
from ppuu.batch import Batch
from ppuu.controllers import register
from ppuu.models import ForwardModel, shipped_checkpoint
from ppuu.models.policy import ASSETS, PolicyNet, load_policy, shipped_policy
from ppuu.observation import Observation

CHECK_BATCH = ASSETS / "check-batch.safetensors"
"""The shipped check batch (8 val-split contexts of the learning data, uint8 frames)."""


def resolve_fm(spec: str | os.PathLike) -> Path:
    """A forward-model checkpoint: an existing path (with or without the suffix) or a shipped name."""
    wpath, jpath = checkpoints.paths(spec)
    if wpath.exists() or jpath.exists():
        return wpath
    return shipped_checkpoint(str(spec))


# ------------------------------------------------------------------------------------------------
# Check batch


def save_check_batch(dataset, path: str | os.PathLike, n: int = 8, seed: int = 7, split: str = "val") -> Path:
    """Write n fixed contexts of `dataset` (ppuu.dataset.EpisodeDataset) to a safetensors file: frames
    (n, 20, 3, 117, 24) and ego (n, 1, 117, 24) uint8, states (n, 20, 5), sizes (n, 2), the logged
    next actions (n, 2) float32.  -> the path."""
    ex = dataset.context_examples(split, n, seed)
    tensors = {
        "context_images": (ex.context_images * 255).round().to(torch.uint8),
        "ego_images": (ex.ego_images * 255).round().to(torch.uint8),
        "context_states": ex.context_states.contiguous(),
        "car_sizes": ex.car_sizes.contiguous(),
        "actions": ex.actions.contiguous(),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata={"split": split, "seed": str(seed), "n": str(n),
                                            "dataset": str(getattr(dataset, "root", ""))})
    return path


def load_check_batch(path: str | os.PathLike = CHECK_BATCH) -> Batch:
    """The check batch as a `Batch` of contexts (no targets: zero-length target tensors)."""
    try:
        t = load_file(str(path))
    except (OSError, ValueError) as exc:
        raise checkpoints.CheckpointError(f"{path}: unreadable check batch ({exc})") from exc
    imgs = t["context_images"].to(torch.float32) / 255.0
    n = imgs.shape[0]
    return Batch(
        context_images=imgs,
        context_states=t["context_states"],
        actions=t["actions"][:, None],
        target_images=torch.zeros(n, 0, *imgs.shape[2:]),
        target_states=torch.zeros(n, 0, 5),
        ego_images=t["ego_images"].to(torch.float32) / 255.0,
        car_sizes=t["car_sizes"],
        target_costs=torch.zeros(n, 0, 3),
    )


def check_metrics(method: str, policy: PolicyNet, fm: ForwardModel, batch: Batch, cfg) -> dict:
    """The metrics recorded for a shipped checkpoint: `evaluate_policy` on the check batch plus the
    policy's raw (clamped, un-normalised) first actions."""
    from ppuu.train.policy import evaluate_policy

    m = evaluate_policy(method, policy, fm, batch, cfg)
    from ppuu.train.policy import with_ego

    frames = with_ego(batch.context_images, batch.ego_images)
    a = policy.act(frames, batch.context_states)
    m["first_actions"] = [[round(float(v), 7) for v in row] for row in a]
    return m


# ------------------------------------------------------------------------------------------------
# Controllers


class PolicyController:
    """A learned policy driving n agents (module docstring: batched, with a per-agent feature cache)."""

    def __init__(self, method: str, checkpoint: str | os.PathLike = "", device: str = "cpu") -> None:
        self.name = method
        self.checkpoint = Path(checkpoint) if checkpoint else shipped_policy(method, 1)
        self.policy = load_policy(self.checkpoint, device=device)
        meta = checkpoints.read_meta(self.checkpoint)
        trained = meta.get("provenance", {}).get("method")
        if trained is not None and trained != method:
            raise ValueError(f"{self.checkpoint}: a {trained} policy, not {method}")
        self.device = torch.device(device)
        self._row: dict = {}
        """Agent id -> its row in the cached arrays."""
        self._feats: torch.Tensor | None = None
        """(n_prev, n_cond, c_f, 14, 3) features of each cached agent's last window."""
        self._last: torch.Tensor | None = None
        """(n_prev, 4, 117, 24) uint8: the newest frame of each cached agent's last window."""
        self.encoded_frames = 0
        """Frames encoded so far (a full window counts n_cond): how well the cache works."""

    def reset(self, ids: Sequence = ()) -> None:
        if isinstance(ids, int):
            ids = range(ids)
        for i in ids:
            self._row.pop(i, None)

    def _features(self, rasters: torch.Tensor, ids: tuple) -> torch.Tensor:
        pol = self.policy
        n, nc = rasters.shape[:2]
        rows = torch.tensor([self._row.get(i, -1) for i in ids], dtype=torch.long)
        inc = rows >= 0
        if bool(inc.any()):
            idx = inc.nonzero().flatten()
            same = (rasters[idx, -2] == self._last[rows[idx]]).flatten(1).all(1)
            inc[idx[~same]] = False
        inc_idx = inc.nonzero().flatten()
        full_idx = (~inc).nonzero().flatten()
        cf = pol.config.per_frame_channels
        feats = torch.empty(n, nc, cf, 14, 3, device=self.device)
        if len(full_idx):
            frames = rasters[full_idx].to(self.device, torch.float32) / 255.0
            feats[full_idx] = pol.encode_frames(frames)
            self.encoded_frames += len(full_idx) * nc
        if len(inc_idx):
            new = pol.encode_frames(rasters[inc_idx, -1].to(self.device, torch.float32) / 255.0)
            feats[inc_idx] = torch.cat([self._feats[rows[inc_idx], 1:], new[:, None]], dim=1)
            self.encoded_frames += len(inc_idx)
        self._feats = feats
        self._last = rasters[:, -1].clone()
        self._row = {i: k for k, i in enumerate(ids)}
        return feats

    @torch.no_grad()
    def act(self, obs: Observation) -> np.ndarray:
        ids = obs.agent_ids()
        rasters = torch.from_numpy(np.ascontiguousarray(obs.rasters))
        states = torch.from_numpy(np.asarray(obs.states, dtype=np.float32)).to(self.device)
        pol = self.policy
        if pol.per_frame:
            a_n = pol.from_inputs(self._features(rasters, ids), states)
        else:
            a_n = pol(rasters.to(self.device, torch.float32) / 255.0, states)
        return pol.clamp_and_denormalise(a_n).to("cpu", torch.float64).numpy()


def make_cfm_pl(checkpoint: str = "") -> PolicyController:
    """CFM PL (Henaff et al. 2019): a policy learned through the coupled forward model."""
    return PolicyController("cfm-pl", checkpoint)


def make_cfm_km_pl(checkpoint: str = "") -> PolicyController:
    """CFM-KM PL (paper): learned through the CFM-KM with the kinematic model for the ego."""
    return PolicyController("cfm-km-pl", checkpoint)


def make_dfm_km_pl(checkpoint: str = "") -> PolicyController:
    """DFM-KM PL (the paper's future work): learned through the kinematic model and C^km only."""
    return PolicyController("dfm-km-pl", checkpoint)


register("cfm-pl", make_cfm_pl)
register("cfm-km-pl", make_cfm_km_pl)
register("dfm-km-pl", make_dfm_km_pl)
