"""The warped world: frames around the zero-action reference poses, resampled to the ego's own KM pose.

The coupled methods (CFM PL, CFM-KM PL) read the PPUU cost off frames centred on the ego, so their
gradient reaches the policy only through how those frames change with the ego's actions.  The shipped
CFM / CFM-KM hardly respond to the action and their proximity gradient points the wrong way (issue 18,
docs/policies.md "A true action gradient").  This module gives them a world whose ego-dependence is
right by construction: a decoupled prediction of the T frames around the zero-action reference poses
r_t (the learned DFM-KM's, or the logged frames rendered there: an upper bound), *resampled* with
`torch.nn.functional.grid_sample` to the frame of the ego's KM state s_t, so that the frame moves with
the ego exactly as a re-rendered world does, and differentiably.

Geometry (ppuu.raster, DESIGN.md §4).  Pixel (i, j) of a frame around pose (c, u) - geometric centre c,
unit heading u, left normal n = (-u_y, u_x) - is the world point c + f_i u + l_j n.  The warped frame's
pixel (i, j) is the world point P = c_s + f_i u_s + l_j n_s; in the reference frame's offsets

    f' = (P - c_r) . u_r = d_1 + c f_i - s l_j,     c = u_r . u_s,   s = n_r . u_s (= u_r x u_s),
    l' = (P - c_r) . n_r = d_2 + s f_i + c l_j,     d_1 = (c_s - c_r) . u_r,   d_2 = (c_s - c_r) . n_r,

and since f_i = (rows/2 - i - 1/2) p, l_j = (cols/2 - j - 1/2) p, grid_sample's normalised coordinates
(align_corners=False: -1 and +1 are the outer edges of the first and last pixel) are

    x = -2 l' / (cols p),   y = -2 f' / (rows p).

The reference poses are detached: the warp is differentiable in s_t only (its gradient is the bilinear
interpolation's, i.e. neighbouring-pixel differences of the reference frame).  Outside the reference
raster the vehicle channel reads 0 (no car known there) and the static channels repeat the border
(the road continues); a KM pose stays within a few metres and a few hundredths of a radian of its
reference over the policies' horizons, so this touches only the outer rows and the outer columns of the
far rows (0.07 rad moves the corners 36 m ahead by 2.5 m sideways), not the masks around the ego.

Use in an unroll (`warped_unroll`; the contract the policy trainer calls, per step t):

    world = dfm_km_reference(fm, batch, T)            # or logged_reference(scenes, batch, T), once
    s = kinematics.step(s, a)                          # the ego's KM state after action t, (B, 5)
    frame = world.at(t, s)                             # (B, 3, 117, 24) centred on s, grad w.r.t. s

and the method's own PPUU cost on the frames (`ppuu.train.mpur.method_cost("cfm-km-pl", ...)`: the
mask sits at the raster centre, the speed detached).  Do not also place C^km's masks by s on these
frames: the frame already moves with s, and a mask moved by s as well would count the motion twice.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ppuu import kinematics
from ppuu.batch import Batch
from ppuu.raster_spec import CH_VEHICLES, DEFAULT_SPEC, RasterSpec


def warp_grid(ref_states: torch.Tensor, states: torch.Tensor, lengths: torch.Tensor,
              spec: RasterSpec = DEFAULT_SPEC) -> torch.Tensor:
    """grid_sample's grid (B, rows, cols, 2) that reads a frame around ref_states at the pixels of a frame
    around states (module docstring).  ref_states, states (B, 5) rear-centre states [world frame, m],
    lengths (B,) [m] (rear centre -> geometric centre).  Differentiable w.r.t. states only."""
    if states.shape != ref_states.shape or states.dim() != 2 or states.shape[-1] != 5:
        raise ValueError(f"states and ref_states: (B, 5) each, got {tuple(states.shape)} and "
                         f"{tuple(ref_states.shape)}")
    ref = ref_states.detach().to(states.dtype)
    lengths = torch.as_tensor(lengths, dtype=states.dtype, device=states.device).reshape(-1, 1)
    ur, us = ref[:, 2:4], states[:, 2:4]
    nr = torch.stack([-ur[:, 1], ur[:, 0]], dim=-1)
    d = (states[:, 0:2] + lengths / 2 * us) - (ref[:, 0:2] + lengths / 2 * ur)
    c = (ur * us).sum(-1)[:, None, None]
    s = (nr * us).sum(-1)[:, None, None]
    d1 = (d * ur).sum(-1)[:, None, None]
    d2 = (d * nr).sum(-1)[:, None, None]
    fwd, left = spec.pixel_offsets(dtype=states.dtype, device=states.device)
    f, lft = fwd[None, :, None], left[None, None, :]
    f_ref = d1 + c * f - s * lft  # (B, rows, cols) offsets in the reference frame [m]
    l_ref = d2 + s * f + c * lft
    x = -2.0 * l_ref / (spec.cols * spec.pixel)
    y = -2.0 * f_ref / (spec.rows * spec.pixel)
    return torch.stack([x, y], dim=-1)


def warp_to_pose(frames: torch.Tensor, ref_states: torch.Tensor, states: torch.Tensor,
                 lengths: torch.Tensor, spec: RasterSpec = DEFAULT_SPEC) -> torch.Tensor:
    """Frames (B, 3, rows, cols) in [0, 1] centred on ref_states (B, 5), resampled (bilinear) to frames
    centred on states (B, 5) of cars of lengths (B,) [m].  Differentiable w.r.t. states (not the frames'
    poses; the frames themselves pass gradients too if they carry any).  Returns (B, 3, rows, cols) in
    the dtype of `states`.  states == ref_states gives the frames back (to float rounding)."""
    if frames.dim() != 4 or frames.shape[1] != 3 or tuple(frames.shape[2:]) != (spec.rows, spec.cols):
        raise ValueError(f"frames: expected (B, 3, {spec.rows}, {spec.cols}), got {tuple(frames.shape)}")
    grid = warp_grid(ref_states, states, lengths, spec)
    img = frames.to(states.dtype)
    # Static channels: border padding (the road goes on); vehicles: zeros (no car known outside).
    static = F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)
    cars = F.grid_sample(img[:, CH_VEHICLES:CH_VEHICLES + 1], grid, mode="bilinear", padding_mode="zeros",
                         align_corners=False)
    return torch.cat([static[:, :CH_VEHICLES], cars, static[:, CH_VEHICLES + 1:]], dim=1)


@dataclass(frozen=True)
class ReferenceFrames:
    """A decoupled world of B samples: T frames around the zero-action reference poses, to be warped."""

    frames: torch.Tensor
    """(B, T, 3, rows, cols) float in [0, 1], no gradient: frame t centred on ref_states[:, t]."""
    ref_states: torch.Tensor
    """(B, T, 5) the zero-action reference trajectory from the last context state (detached)."""
    lengths: torch.Tensor
    """(B,) ego lengths [m]."""
    source: str
    """What predicted the frames: "dfm-km" (the learned model) or "logged" (the log, an upper bound)."""

    def at(self, t: int, states: torch.Tensor) -> torch.Tensor:
        """Frame t (B, 3, rows, cols) seen from the KM states (B, 5) after action t; grad w.r.t. states."""
        return warp_to_pose(self.frames[:, t], self.ref_states[:, t], states, self.lengths)

    def all(self, states: torch.Tensor) -> torch.Tensor:
        """All T frames (B, T, 3, rows, cols) seen from the KM states (B, T, 5), in one resampling."""
        b, T = states.shape[:2]
        out = warp_to_pose(self.frames[:, :T].flatten(0, 1), self.ref_states[:, :T].flatten(0, 1),
                           states.flatten(0, 1), self.lengths.repeat_interleave(T))
        return out.view(b, T, *out.shape[1:])


def reference_poses(context_states: torch.Tensor, T: int) -> torch.Tensor:
    """(B, T, 5) zero-action reference trajectory from the last of the context states (B, n, 5), as
    ppuu.train.mpur's dfm-km-pl builds it (the poses the DFM-KM's frames are centred on)."""
    last = context_states[:, -1]
    return kinematics.rollout(last, torch.zeros(last.shape[0], T, 2, dtype=last.dtype, device=last.device))


@torch.no_grad()
def dfm_km_reference(fm, batch: Batch, T: int, z: torch.Tensor | None = None) -> ReferenceFrames:
    """The learned DFM-KM's T frames from the batch's context (eval mode, z = 0 unless given (B, T, nz)),
    around the reference poses: CFM-KM PL's world in the "warped DFM-KM" variant (beyond the paper)."""
    if fm.config.variant != "dfm-km":
        raise ValueError(f"a warped world predicts with a dfm-km forward model, got {fm.config.variant}")
    r = fm.unroll(batch.context_images, horizon=T, z="zero" if z is None else z)
    return ReferenceFrames(r.images, reference_poses(batch.context_states, T),
                           batch.car_sizes[:, 0].to(batch.context_states.dtype), "dfm-km")


@torch.no_grad()
def logged_reference(scenes, batch: Batch, T: int) -> ReferenceFrames:
    """The log's other cars of the T target frames rendered around the reference poses
    (ppuu.train.logged_world.LoggedScenes; uint8-quantised as the co-simulation's frames): the upper
    bound of the warped world, a perfect decoupled prediction."""
    ref = reference_poses(batch.context_states, T)
    frames = torch.stack([scenes.render(t, ref[:, t]) for t in range(T)], dim=1)
    return ReferenceFrames(frames.to(ref.dtype), ref, batch.car_sizes[:, 0].to(ref.dtype), "logged")


def warped_unroll(policy, batch: Batch, world: ReferenceFrames, T: int):
    """CFM-KM PL (or CFM PL) through a warped world: at step t the policy acts on its window, the
    kinematic model moves it, and frame t of the world is warped to its new (non-detached) KM state; that
    frame enters its window and the PPUU cost.  Returns a `ppuu.train.unroll.Unroll` whose images are
    centred on its states (so `method_cost("cfm-km-pl", ...)` reads the cost at the raster centre) and
    whose ref_states are None.  Gradients reach the policy through the warp and through its window."""
    from ppuu.train.unroll import kinematic_unroll

    dtype = batch.context_images.dtype
    return kinematic_unroll(policy, batch, T, lambda t, s: world.at(t, s).to(dtype))[0]
