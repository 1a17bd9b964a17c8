"""The contract between the learning data and the models: normaliser statistics and training batches.

`ppuu.dataset` produces `Batch`es from the episodes that `cosim.learn.dataset_build` writes; the forward
models and policies (ppuu.models, ppuu.train) consume them.  Everything here is SI and world-frame as in
DESIGN.md §4: states s = (x, y, u_x, u_y, v) of the rear centre [m, unit, m/s], actions (a0 [m/s^2],
a1 [rad/s]).  Batches hold raw (un-normalised) states and actions; the models normalise with the
`Normaliser` they were built with, so a checkpoint carries its own statistics.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch


@dataclass(frozen=True)
class Normaliser:
    """Train-split z-score statistics of states and actions (PPUU: (x - mean) / (std + 1e-8))."""

    state_mean: tuple[float, float, float, float, float]
    """Mean of (x [m], y [m], u_x, u_y, v [m/s])."""
    state_std: tuple[float, float, float, float, float]
    """Standard deviation of the same."""
    action_mean: tuple[float, float]
    """Mean of (a0 [m/s^2], a1 [rad/s])."""
    action_std: tuple[float, float]
    """Standard deviation of the same."""

    EPS = 1e-8

    def _t(self, values, like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(values, dtype=like.dtype, device=like.device)

    def normalise_states(self, s: torch.Tensor) -> torch.Tensor:
        """(..., 5) raw -> z-scored."""
        return (s - self._t(self.state_mean, s)) / (self._t(self.state_std, s) + self.EPS)

    def denormalise_states(self, z: torch.Tensor) -> torch.Tensor:
        return z * (self._t(self.state_std, z) + self.EPS) + self._t(self.state_mean, z)

    def normalise_actions(self, a: torch.Tensor) -> torch.Tensor:
        """(..., 2) raw -> z-scored."""
        return (a - self._t(self.action_mean, a)) / (self._t(self.action_std, a) + self.EPS)

    def denormalise_actions(self, z: torch.Tensor) -> torch.Tensor:
        return z * (self._t(self.action_std, z) + self.EPS) + self._t(self.action_mean, z)

    def to_dict(self) -> dict:
        return {k: list(v) for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict) -> Normaliser:
        try:
            return Normaliser(tuple(d["state_mean"]), tuple(d["state_std"]), tuple(d["action_mean"]),
                              tuple(d["action_std"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"normaliser statistics: missing or malformed field ({exc})") from exc


@dataclass(frozen=True)
class Batch:
    """B training samples of `n_cond` context frames and `n_pred` target frames (PPUU's get_batch_fm).

    Frame t0 is the sample's first context frame; context = frames t0 .. t0+n_cond-1, targets = frames
    t0+n_cond .. t0+n_cond+n_pred-1.  `actions[:, k]` is the logged action at frame t0+n_cond-1+k: it maps
    the state of that frame onto the next one (the last context state onto the first target state for
    k = 0), exactly, through ppuu.kinematics.step.
    """

    context_images: torch.Tensor
    """(B, n_cond, 3, 117, 24) float32 in [0, 1]: lanes, vehicles, off-road."""
    context_states: torch.Tensor
    """(B, n_cond, 5) float32, raw."""
    actions: torch.Tensor
    """(B, n_pred, 2) float32, raw."""
    target_images: torch.Tensor
    """(B, n_pred, 3, 117, 24) float32 in [0, 1]."""
    target_states: torch.Tensor
    """(B, n_pred, 5) float32, raw."""
    ego_images: torch.Tensor
    """(B, 1, 117, 24) float32 in [0, 1]: the ego footprint channel (constant over an episode)."""
    car_sizes: torch.Tensor
    """(B, 2) float32: length, width [m]."""
    target_costs: torch.Tensor
    """(B, n_pred, 3) float32: the PPUU proximity, lane and off-road costs of the target frames."""
    prior_images: torch.Tensor | None = None
    """(B, n_pred, 3, 117, 24) float32 in [0, 1]: the constant-velocity prediction of the target frames,
    seen from the same poses (`EpisodeDataset.constant_velocity`), for a forward model with prior
    'constant-velocity'; None otherwise."""

    def __len__(self) -> int:
        return self.context_images.shape[0]

    def _map(self, fn) -> Batch:
        return Batch(**{k: None if v is None else fn(v) for k, v in self.__dict__.items()})

    def to(self, device: torch.device | str) -> Batch:
        return self._map(lambda v: v.to(device, non_blocking=True))

    def subset(self, idx) -> Batch:
        """Samples idx (a slice, or a 1-d index tensor, in its order) of every field."""
        return self._map(lambda v: v[idx])


def with_ego(frames: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
    """frames (B, T, 3, H, W) + ego footprint (B, 1, H, W) -> (B, T, 4, H, W): a policy's input."""
    return torch.cat([frames, ego[:, None].expand(-1, frames.shape[1], -1, -1, -1)], dim=2)
