"""The learned-policy controllers `cfm-pl`, `cfm-km-pl` and `dfm-km-pl` (docs/policies.md).

Each wraps a policy checkpoint (ppuu.models.policy): `--controller cfm-km-pl@PATH`, or without a path
the shipped seed-1 checkpoint (ppuu/assets/policy/METHOD-cpu-s1).  Batched: one `act` drives all n agents
of the observation (the ego, or ~150 traffic vehicles) in one forward pass.

*Feature cache.*  A per-frame policy (the cpu preset) encodes each 4-channel frame by itself, so a
controller called every step needs to encode only the newest frame of each agent: it keeps, per agent
id, the features of its last window and the newest raw frame.  An agent whose window is its previous
window shifted by one (checked: the second-to-last frame is bit-equal to the frame cached last step) gets
one new frame encoded; any other agent (new, reset, or a window that does not continue) is encoded from
scratch.  The features live in a sliding store (`_FeatureStore`): a row per agent holding 2 x n_cond
frames' features, the window a slice of it, so a step writes one frame per agent and gathers the
windows once, straight into the mixer's input (no per-step shift, gather-then-concatenate copies).  The
actions are bit-identical to the uncached forward pass on the same windows (the per-frame convolutions
do not depend on the batch they run in; tested).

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

from ppuu import checkpoint_ref, checkpoints
from ppuu.batch import Batch, with_ego
from ppuu.checkpoint_ref import NAME_DIGITS, CheckpointRef
from ppuu.control.base import Requirements
from ppuu.models.policy import ASSETS, load_policy, shipped_policy
from ppuu.observation import Observation

CHECK_BATCH = ASSETS / "check-batch.safetensors"
"""The shipped check batch (8 val-split contexts of the learning data, uint8 frames)."""

HASH_DIGITS = NAME_DIGITS
"""Hex digits of the weights' sha256 in a canonical policy spec (`ppuu.checkpoint_ref.NAME_DIGITS`)."""


def policy_ref(method: str, ref: str = "") -> CheckpointRef:
    """The `CheckpointRef` of a policy reference 'REF[#HASH]' of `method`: '' the shipped seed-1 one, a
    path (with or without the suffix) or a shipped name ('cfm-km-pl-cpu-s2'); a given HASH must match
    the weights.  The checkpoint must be a policy, and one trained for `method` where its provenance
    says (`CheckpointError` naming the file otherwise)."""
    name, _ = checkpoint_ref.parse(ref)
    try:
        out = checkpoint_ref.resolve("policy", ref, default=checkpoint_ref.shipped("policy", method, 1),
                                     label=f"{method}@{ref}")
    except checkpoints.CheckpointError as exc:
        if name and "no shipped" in str(exc):  # a name that is neither a file nor shipped: what is
            have = sorted(p.stem for p in ASSETS.glob(f"{method}-*.safetensors"))
            raise checkpoints.CheckpointError(f"{method}@{name}: no such checkpoint file or shipped policy "
                                              f"(shipped: {', '.join(have) or 'none'})") from None
        raise
    meta = checkpoints.read_meta(out.path, kind="policy")
    trained = meta.get("provenance", {}).get("method")
    if trained is not None and trained != method:
        raise checkpoints.CheckpointError(f"{out.path}: a {trained} policy, not {method}")
    return out


def policy_path(method: str, ref: str = "") -> Path:
    """The checkpoint file a policy reference names (`policy_ref`; a '#HASH' suffix must match)."""
    return policy_ref(method, ref).path


def canonical_policy(method: str, ref: str = "") -> str:
    """'METHOD[@REF[#HASH]]' in canonical form 'METHOD@REF#HASH': REF the shipped checkpoint's name (for
    a file in ppuu/assets/policy) or the path as given, HASH the first HASH_DIGITS hex digits of its
    weights' sha256.  A given HASH must match (`CheckpointError` naming both)."""
    return f"{method}@{policy_ref(method, ref).canonical}"


def resolve_policy(method: str, ref: str) -> Path:
    """The checkpoint path of a policy reference 'REF[#HASH]' (a given HASH must match its weights)."""
    return policy_path(method, ref)


def resolve_fm(spec: str | os.PathLike) -> Path:
    """A forward-model checkpoint: an existing path (with or without the suffix) or a shipped name."""
    wpath, jpath = checkpoints.paths(spec)
    if wpath.exists() or jpath.exists():
        return wpath
    return checkpoint_ref.shipped_path("forward-model", str(spec))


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
    write_check_batch_json(path, dataset=str(getattr(dataset, "root", "")))
    return path


def write_check_batch_json(path: str | os.PathLike, dataset: str = "") -> Path:
    """The provenance JSON beside a check batch: its embedded metadata (split, seed, n, dataset), the
    file's sha256, and the sha256 of the dataset's manifest (which names its sources, code version and
    split) where the dataset is at hand.  -> the JSON path."""
    import hashlib
    import json

    from safetensors import safe_open

    path = Path(path)
    with safe_open(str(path), "pt") as fh:
        meta = dict(fh.metadata() or {})
    dataset = dataset or meta.get("dataset", "")
    manifest = Path(dataset) / "manifest.json" if dataset else None
    info = {
        "what": ("fixed val-split contexts for the shipped-policy checks "
                 "(ppuu.control.policy.save_check_batch)"),
        "split": meta.get("split"), "seed": int(meta.get("seed", -1)), "n": int(meta.get("n", -1)),
        "dataset": dataset,
        "dataset_manifest_sha256": (hashlib.sha256(manifest.read_bytes()).hexdigest()
                                    if manifest is not None and manifest.is_file() else ""),
        "file_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
    }
    jpath = path.with_suffix(".json")
    jpath.write_text(json.dumps(info, indent=2) + "\n")
    return jpath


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


# ------------------------------------------------------------------------------------------------
# Controllers


class PolicyController:
    """A learned policy driving n agents (module docstring: batched, with a per-agent feature cache)."""

    requirements = Requirements()

    def __init__(self, method: str, checkpoint: str | os.PathLike = "", device: str = "cpu",
                 channels_last: bool = False) -> None:
        self.name = method
        self.checkpoint = Path(checkpoint) if checkpoint else shipped_policy(method, 1)
        self.policy = load_policy(self.checkpoint, device=device)
        self.channels_last = bool(channels_last) and not self.policy.per_frame
        """Opt-in, stacked (paper-preset) policies only: the 80 stacked channels go to the encoder in
        channels-last memory (oneDNN's faster convolution kernels, ~1.7x on the encoder at 150 agents
        here; docs/performance.md).  The actions change at float-rounding level (summation order; the
        bench measures it), so it is off by default."""
        if self.channels_last:
            self.policy = self.policy.to(memory_format=torch.channels_last)
        meta = checkpoints.read_meta(self.checkpoint)
        trained = meta.get("provenance", {}).get("method")
        if trained is not None and trained != method:
            raise ValueError(f"{self.checkpoint}: a {trained} policy, not {method}")
        self.device = torch.device(device)
        self._store = _FeatureStore(self.policy.config) if self.policy.per_frame else None
        """The per-frame policy's feature cache (module docstring)."""
        self._buf: torch.Tensor | None = None
        self._buf_cl: torch.Tensor | None = None
        self.encoded_frames = 0
        """Frames encoded so far (a full window counts n_cond): how well the cache works."""

    def reset(self, ids: Sequence = ()) -> None:
        if isinstance(ids, int):
            ids = range(ids)
        if self._store is not None:
            self._store.forget(ids)

    def _float(self, u8: torch.Tensor) -> torch.Tensor:
        """uint8 -> float32 / 255 (the training data's conversion) through a reused buffer: a fresh
        allocation per call costs more than the conversion at 150 agents."""
        n = u8.numel()
        if self._buf is None or self._buf.numel() < n:
            self._buf = torch.empty(n, dtype=torch.float32, device=self.device)
        return self._buf[:n].view(u8.shape).copy_(u8).div_(255.0)

    def _float_channels_last(self, u8: torch.Tensor) -> torch.Tensor:
        """(n, n_cond, 4, H, W) uint8 -> the same as float32 / 255, laid out channels-last over the
        n_cond * 4 stacked channels (one transposing copy into a reused buffer)."""
        n, nc, ch, hh, ww = u8.shape
        size = u8.numel()
        if self._buf_cl is None or self._buf_cl.numel() < size:
            self._buf_cl = torch.empty(size, dtype=torch.float32, device=self.device)
        out = self._buf_cl[:size].view(n, hh, ww, nc * ch).permute(0, 3, 1, 2)  # NCHW view of NHWC memory
        out.copy_(u8.reshape(n, nc * ch, hh, ww)).div_(255.0)
        return out.unflatten(1, (nc, ch))

    def _features(self, rasters: np.ndarray, ids: tuple) -> torch.Tensor:
        """Features (n, n_cond, c_f, 14, 3), contiguous, of the windows rasters (n, n_cond, 4, H, W) uint8
        (NumPy: the co-simulation's ring-buffer views are read where needed, never copied whole)."""
        pol = self.policy
        store = self._store
        rows, cont = store.continuing(ids, rasters)
        q = store.advance(rows[cont])
        inc_idx, full_idx = np.flatnonzero(cont), np.flatnonzero(~cont)
        t = _strided_tensor(rasters)
        if len(full_idx):  # new, reset or discontinued agents: their whole window
            frames = self._float(torch.from_numpy(rasters[full_idx]))
            store.feats[torch.from_numpy(rows[full_idx]), q:q + store.n_cond] = pol.encode_frames(frames)
            self.encoded_frames += len(full_idx) * store.n_cond
        if len(inc_idx):  # the common case: one new frame per agent
            newest = t[:, -1] if len(full_idx) == 0 else torch.from_numpy(rasters[inc_idx, -1])
            store.feats[torch.from_numpy(rows[inc_idx]), q + store.n_cond - 1] = \
                pol.encode_frames(self._float(newest))
            self.encoded_frames += len(inc_idx)
        store.keep(ids, rows, rasters[:, -1])
        return store.window(rows)

    @torch.inference_mode()
    def act(self, obs: Observation) -> np.ndarray:
        ids = obs.agent_ids()
        states = torch.from_numpy(np.ascontiguousarray(obs.states, dtype=np.float32)).to(self.device)
        pol = self.policy
        if pol.per_frame:
            a_n = pol.from_inputs(self._features(obs.rasters, ids), states)
        else:
            # A stacked (paper-preset) policy re-encodes every window in full: the float copy of 150
            # windows is 135 MB, so it goes through the reused buffer (same values as .float() / 255),
            # read straight from the ring-buffer view (a uint8 copy first would be 34 MB more).
            rasters = _strided_tensor(obs.rasters)
            frames = self._float_channels_last(rasters) if self.channels_last else self._float(rasters)
            a_n = pol(frames, states)
            self.encoded_frames += rasters.shape[0] * rasters.shape[1]
        return pol.clamp_and_denormalise(a_n).to("cpu", torch.float64).numpy()


def observations_from_batch(batch: Batch, k: int) -> list[Observation]:
    """k consecutive Observations of a Batch (n_pred >= k - 1): window t holds frames t .. t+19 with the
    ego channel, t = 0..k-1, agent ids 'agent0'..; no neighbours (the learned controllers read rasters
    and states only).  For timing and for tests of the controllers outside the co-simulation."""
    from ppuu.observation import Neighbours

    imgs = with_ego(torch.cat([batch.context_images, batch.target_images], 1), batch.ego_images)
    if imgs.shape[1] < 19 + k:
        raise ValueError(f"observations_from_batch: {k} windows need {19 + k} frames, the batch has "
                         f"{imgs.shape[1]}")
    u8 = (imgs * 255).round().to(torch.uint8).numpy()
    states = torch.cat([batch.context_states, batch.target_states], 1).numpy().astype(np.float32)
    n = len(batch)
    nb = Neighbours(np.zeros((n, 0, 2)), np.zeros((n, 0, 2)), np.zeros((n, 0)), np.zeros((n, 0)),
                    np.zeros((n, 0)), np.zeros((n, 0), dtype=bool))
    sizes = batch.car_sizes.numpy().astype(np.float64)
    ids = tuple(f"agent{i}" for i in range(n))
    return [Observation(u8[:, t:t + 20], states[:, t:t + 20], sizes[:, 0], sizes[:, 1], np.zeros(n),
                        np.tile([1.0, 0.0], (n, 1)), nb, ids=ids) for t in range(k)]


def _strided_tensor(a: np.ndarray) -> torch.Tensor:
    """A tensor sharing `a`'s memory, strides included (a copy only where torch cannot view it)."""
    try:
        return torch.from_numpy(a)
    except ValueError:  # negative strides
        return torch.from_numpy(np.ascontiguousarray(a))


class _FeatureStore:
    """The per-frame features of each agent's recent frames, for `PolicyController`'s cache.

    `feats` (capacity, 2 * n_cond, c_f, 14, 3): row r holds agent r's frame features in time order; the
    current window of every agent is the slice [q, q + n_cond) (`q` shared by all rows), so a step
    advances q by one and writes the newest frame at q + n_cond - 1; once the slice reaches the end, the
    last n_cond - 1 frames move to the front (one copy every n_cond + 1 steps).  `last` (capacity, 4,
    117, 24) uint8: each row's newest raw frame, to check that a window continues.  Rows of agents absent
    from a step are freed."""

    def __init__(self, config) -> None:
        self.n_cond = config.n_cond
        self.shape = (config.per_frame_channels, 14, 3)
        self.frame_shape = (config.channels, 117, 24)
        self.feats = torch.empty(0, 2 * self.n_cond, *self.shape)
        self.last = np.empty((0, *self.frame_shape), dtype=np.uint8)
        self.q = 0
        self.row: dict = {}
        """Agent id -> its row."""

    def forget(self, ids) -> None:
        for i in ids:
            self.row.pop(i, None)

    def continuing(self, ids: tuple, rasters: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (rows (n,) int64: each agent's row, new agents given free ones; continuing (n,) bool: the
        agent's window is its cached one shifted by one frame) for windows rasters (n, n_cond, 4, H, W)
        uint8.  Grows the store where needed."""
        n = len(ids)
        rows = np.array([self.row.get(i, -1) for i in ids], dtype=np.int64)
        cont = rows >= 0
        if cont.any():
            idx = np.flatnonzero(cont)
            # NumPy's fancy indexing copies whole frames (torch's gathers element by element).
            same = (_words(rasters[idx, -2]) == _words(self.last[rows[idx]])).all(1)
            cont[idx[~same]] = False
        taken = np.zeros(max(self.feats.shape[0], n), dtype=bool)
        taken[rows[cont]] = True
        new = np.flatnonzero(~cont)
        rows[new] = np.flatnonzero(~taken)[:len(new)]
        if n > self.feats.shape[0]:
            self._grow(n)
        return rows, cont

    def _grow(self, n: int) -> None:
        cap = max(n, 2 * self.feats.shape[0])
        feats = torch.empty(cap, *self.feats.shape[1:])
        feats[:self.feats.shape[0]] = self.feats
        last = np.zeros((cap, *self.frame_shape), dtype=np.uint8)
        last[:self.last.shape[0]] = self.last
        self.feats, self.last = feats, last

    def advance(self, rows: np.ndarray) -> int:
        """Move the windows on by one frame (rows: the continuing agents' rows, whose last n_cond - 1
        frames must survive a wrap).  -> the new window start q."""
        q = self.q + 1
        if q + self.n_cond > self.feats.shape[1]:
            if len(rows):
                t = torch.from_numpy(rows)
                self.feats[t, :self.n_cond - 1] = self.feats[t, q:q + self.n_cond - 1]
            q = 0
        self.q = q
        return q

    def keep(self, ids: tuple, rows: np.ndarray, newest: np.ndarray) -> None:
        """Remember this step's agents (rows) and their newest frames (n, 4, 117, 24) uint8."""
        self.last[rows] = newest
        self.row = dict(zip(ids, rows.tolist(), strict=True))

    def window(self, rows: np.ndarray) -> torch.Tensor:
        """(n, n_cond, c_f, 14, 3) contiguous: the current windows of the agents in rows (one gather)."""
        return self.feats[:, self.q:self.q + self.n_cond].index_select(0, torch.from_numpy(rows))


def _words(frames: np.ndarray) -> np.ndarray:
    """(n, ...) uint8 -> (n, k) int64 views (a frame of 4 x 117 x 24 bytes is 1404 words): 8x fewer
    comparisons."""
    flat = np.ascontiguousarray(frames).reshape(frames.shape[0], -1)
    return flat.view(np.int64) if flat.shape[1] % 8 == 0 else flat


def make_cfm_pl(checkpoint: str = "") -> PolicyController:
    """CFM PL (Henaff et al. 2019): a policy learned through the coupled forward model."""
    return PolicyController("cfm-pl", checkpoint)


def make_cfm_km_pl(checkpoint: str = "") -> PolicyController:
    """CFM-KM PL (paper): learned through the CFM-KM with the kinematic model for the ego."""
    return PolicyController("cfm-km-pl", checkpoint)


def make_dfm_km_pl(checkpoint: str = "") -> PolicyController:
    """DFM-KM PL (the paper's future work): learned through the kinematic model and C^km only."""
    return PolicyController("dfm-km-pl", checkpoint)

