"""Synthetic training batches: a straight road with cars moving at constant speeds in their lanes.

For tests and smoke runs before (or without) the real dataset.  The frames follow the raster geometry of
ppuu.raster_spec (row 0 ahead, 0.617 m pixels, lanes 3.7 m apart); the ego drives along +x with the
logged actions integrated by ppuu.kinematics, so `Batch`'s contract holds exactly (first target state =
step(last context state, actions[0])).  With target_frames='reference' the target frames are centred on
the ego's zero-action reference trajectory instead, as the DFM-KM data are.
"""

from __future__ import annotations

import torch

from ppuu import kinematics
from ppuu.batch import Batch, Normaliser
from ppuu.raster_spec import DEFAULT_SPEC, LANE_WIDTH

NORMALISER = Normaliser(state_mean=(150.0, 0.0, 1.0, 0.0, 12.0), state_std=(90.0, 3.0, 0.05, 0.05, 4.0),
                        action_mean=(0.0, 0.0), action_std=(0.5, 0.02))
"""Statistics that fit the synthetic states and actions."""


def _render(ego_xy: torch.Tensor, cars: torch.Tensor) -> torch.Tensor:
    """Frames (B, T, 3, rows, cols) of cars (B, T, m, 4: x, y centre [m], length, width) seen from ego
    centres ego_xy (B, T, 2) heading +x.  Soft (area-coverage) rectangles, so motion is sub-pixel smooth."""
    spec = DEFAULT_SPEC
    forward, left = spec.pixel_offsets(dtype=torch.float32)
    b, t = ego_xy.shape[:2]
    frames = torch.zeros(b, t, 3, spec.rows, spec.cols)
    # Lane markings every 3.7 m at y = +-1.85, +-5.55 (world y; the ego rides the middle lane at y ~ 0).
    wy = ego_xy[..., 1, None] + left  # (B, T, cols) world y of each column
    for k in (-1.5, -0.5, 0.5, 1.5):
        d = (wy - k * LANE_WIDTH).abs()
        frames[:, :, 0] += (1.0 - d / spec.pixel).clamp(0, 1)[:, :, None, :]
    frames[:, :, 2] = (wy > 2 * LANE_WIDTH).float()[:, :, None, :].expand(-1, -1, spec.rows, -1)
    half = spec.pixel / 2
    rel_x = cars[..., 0] - ego_xy[..., 0, None]  # (B, T, m)
    rel_y = cars[..., 1] - ego_xy[..., 1, None]
    lo_f, hi_f = rel_x - cars[..., 2] / 2, rel_x + cars[..., 2] / 2
    lo_l, hi_l = rel_y - cars[..., 3] / 2, rel_y + cars[..., 3] / 2
    cov_f = ((torch.minimum(forward + half, hi_f[..., None]) - torch.maximum(forward - half, lo_f[..., None]))
             / spec.pixel).clamp(0, 1)  # (B, T, m, rows)
    cov_l = ((torch.minimum(left + half, hi_l[..., None]) - torch.maximum(left - half, lo_l[..., None]))
             / spec.pixel).clamp(0, 1)  # (B, T, m, cols)
    frames[:, :, 1] = torch.einsum("btmr,btmc->btrc", cov_f, cov_l).clamp(0, 1)
    return frames.clamp(0, 1)


def synthetic_batch(batch_size: int, n_cond: int = 20, n_pred: int = 10,
                    generator: torch.Generator | None = None, target_frames: str = "actual",
                    n_cars: int = 6) -> Batch:
    """B samples of a synthetic scene (module docstring); deterministic for a seeded `generator`."""
    if target_frames not in ("actual", "reference"):
        raise ValueError(f"target_frames: 'actual' or 'reference', got {target_frames!r}")
    g = generator
    b, T = batch_size, n_cond + n_pred
    rnd = lambda *s: torch.rand(*s, generator=g)  # noqa: E731
    v0 = 8.0 + 8.0 * rnd(b)
    s0 = torch.stack([50.0 + 100.0 * rnd(b), (rnd(b) - 0.5) * 0.6, torch.ones(b), torch.zeros(b), v0], -1)
    a0 = (rnd(b, T - 1) - 0.5) * 1.0
    a1 = torch.zeros(b, T - 1)
    actions_all = torch.stack([a0, a1], -1)
    states = torch.cat([s0[:, None], kinematics.rollout(s0, actions_all)], 1)  # (B, T, 5)
    length = torch.full((b,), 4.5)
    width = torch.full((b,), 1.8)
    centre = states[..., :2] + 0.5 * length[:, None, None] * states[..., 2:4]
    lanes = torch.randint(-1, 2, (b, n_cars), generator=g).float() * LANE_WIDTH
    start = (rnd(b, n_cars) - 0.5) * 60.0 + centre[:, :1, 0]
    speed = v0[:, None] + (rnd(b, n_cars) - 0.5) * 8.0
    tt = torch.arange(T, dtype=torch.float32) * kinematics.DT
    cx = start[:, None, :] + speed[:, None, :] * tt[None, :, None]  # (B, T, m)
    lane_y = lanes[:, None].expand(-1, T, -1)
    cars = torch.stack([cx, lane_y, torch.full_like(cx, 4.5), torch.full_like(cx, 1.8)], -1)
    frames = _render(centre, cars)
    if target_frames == "reference":
        ref = kinematics.rollout(states[:, n_cond - 1], torch.zeros(b, n_pred, 2))
        ref_centre = ref[..., :2] + 0.5 * length[:, None, None] * ref[..., 2:4]
        targets = _render(ref_centre, cars[:, n_cond:])
    else:
        targets = frames[:, n_cond:]
    ego = torch.zeros(b, 1, DEFAULT_SPEC.rows, DEFAULT_SPEC.cols)
    ego[:, :, 55:62, 10:14] = 1.0
    return Batch(
        context_images=frames[:, :n_cond].contiguous(),
        context_states=states[:, :n_cond].contiguous(),
        actions=actions_all[:, n_cond - 1:].contiguous(),
        target_images=targets.contiguous(),
        target_states=states[:, n_cond:].contiguous(),
        ego_images=ego,
        car_sizes=torch.stack([length, width], -1),
        target_costs=torch.zeros(b, n_pred, 3),
    )
