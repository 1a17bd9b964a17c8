"""What a policy unroll carries, shared by the trainer (ppuu.train.mpur) and the worlds it unrolls
through (ppuu.train.warped_world): the policy's sliding window of inputs and the unroll's record."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ppuu.models.policy import PolicyNet


class PolicyWindow:
    """The policy's sliding inputs along an unroll: per-frame features (per-frame) or 4-channel frames
    (stacked), oldest first; `push` appends the encoding of a new 4-channel frame (B, 4, H, W)."""

    def __init__(self, policy: PolicyNet, frames4: torch.Tensor):
        self.policy = policy
        self.inputs = policy.inputs(frames4[:, -policy.config.n_cond:])

    def push(self, frame4: torch.Tensor) -> None:
        new = self.policy.encode_frames(frame4) if self.policy.per_frame else frame4
        self.inputs = torch.cat([self.inputs[:, 1:], new[:, None]], dim=1)


@dataclass(frozen=True)
class Unroll:
    """A policy unroll of T steps through the models."""

    actions_n: torch.Tensor
    """(B, T, 2) the policy's normalised outputs (unclamped)."""
    executed_n: torch.Tensor
    """(B, T, 2) the executed normalised actions: actions_n clamped to +-action_clip."""
    actions: torch.Tensor
    """(B, T, 2) the executed actions, raw (a0 [m/s^2], a1 [rad/s]): the outputs clamped to +-action_clip
    std and un-normalised, as the controller executes them."""
    images: torch.Tensor
    """(B, T, 3, 117, 24) the predicted frames the costs are read from."""
    states: torch.Tensor
    """(B, T, 5) ego states after each action (CFM: predicted; KM methods: the kinematic model's)."""
    ref_states: torch.Tensor | None
    """(B, T, 5) the reference poses the frames are centred on (dfm-km-pl), else None."""


def kinematic_unroll(policy: PolicyNet, batch, T: int, frame_at) -> tuple[Unroll, torch.Tensor]:
    """T steps of a policy moved by the kinematic model through a world that renders each frame at its
    KM state: at step t the policy acts on its window, `kinematics.step` moves it, and frame_at(t, s)
    ((B, 3, 117, 24), in the context's dtype) enters its window and the unroll.  -> (the Unroll with
    ref_states None, the (B, T, 5) KM states); the caller says what the frames are centred on."""
    from ppuu import kinematics
    from ppuu.batch import with_ego

    ctx_i, ctx_s, ego = batch.context_images, batch.context_states, batch.ego_images
    pwin = PolicyWindow(policy, with_ego(ctx_i, ego))
    win_s, s = ctx_s[:, -policy.config.n_cond:], ctx_s[:, -1]
    acts_n, acts, images, states = [], [], [], []
    for t in range(T):
        a_n = policy.from_inputs(pwin.inputs, win_s)
        a = policy.clamp_and_denormalise(a_n)
        s = kinematics.step(s, a)
        frame = frame_at(t, s)
        win_s = torch.cat([win_s[:, 1:], s[:, None]], dim=1)
        acts_n.append(a_n)
        acts.append(a)
        states.append(s)
        images.append(frame)
        if t + 1 < T:
            pwin.push(torch.cat([frame, ego], dim=1))
    a_n, st = torch.stack(acts_n, 1), torch.stack(states, 1)
    clip = policy.config.action_clip
    return Unroll(a_n, a_n.clamp(-clip, clip), torch.stack(acts, 1), torch.stack(images, 1), st, None), st
