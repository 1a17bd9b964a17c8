"""The policy network of PPUU (reference digest §5), on the forward models' encoder.

    h   = enc(n_cond frames x 4 channels) + state_mlp(n_cond ego states, z-scored)
    a_n = fc(proj(h)),   proj: Linear(nf*14*3 -> hidden),   fc: 3 x [ReLU, Linear(hidden, hidden)],
                         ReLU, Linear(hidden -> 2)

The output a_n is a *normalised* action (z-scored with the policy's `Normaliser`, the forward model's /
dataset's statistics).  At inference (`act`) it is clamped to +-`action_clip` (3) and un-normalised to
(a0 [m/s^2], a1 [rad/s]), as PPUU's DeterministicPolicy does; training back-propagates through the
unclamped output (the reference does not clamp there either).

Channels: lanes, vehicles, off-road (the forward model's three) plus the ego footprint, float in [0, 1],
(117, 24), row 0 ahead (ppuu.raster_spec).  States are raw SI (x, y [m], u_x, u_y, v [m/s]).

Presets (`POLICY_PRESETS`):

* ``tiny``  : a handful of channels, for tests;
* ``cpu``   : per-frame encoding (each frame encoded once by a shared conv stack, the n_cond feature maps
  mixed by a 1x1 convolution: the forward models' cpu deviation), so an unroll - and a controller that
  is called every step - encodes only the newest frame; nf 32, hidden 128;
* ``paper`` : the reference sizes: one conv stack over the 80 stacked channels, nf 256, hidden 256
  (6.5 M parameters).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from torch import nn

from ppuu import checkpoints
from ppuu.batch import Normaliser
from ppuu.models.blocks import FEATURE_H, FEATURE_W, MLP, NormalisedModule, add_frame_encoder
from ppuu.models.config import config_from_dict

KIND = "policy"
"""The checkpoint kind of policies."""

ASSETS = Path(__file__).resolve().parents[1] / "assets" / "policy"
"""Where the shipped policy checkpoints live (package data)."""


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture of one policy network (everything needed to rebuild it from a checkpoint's JSON)."""

    nfeature: int = 256
    """Channels of the 14x3 feature map and width of the state MLP (reference: 256)."""
    hidden: int = 256
    """Width of the projection and of the three hidden layers (reference: 256)."""
    hidden_layers: int = 3
    """Hidden Linear layers after the projection (reference: 3)."""
    n_cond: int = 20
    """Context frames and states the policy sees [frames of 0.1 s]."""
    frame_encoding: str = "stacked"
    """'stacked': one conv stack over n_cond*4 stacked channels (reference); 'per-frame': a shared conv
    stack per frame, mixed by a 1x1 conv (features reusable along an unroll and across control steps)."""
    frame_features: int = 0
    """Channels per frame of the per-frame encoder's output (0: nfeature // 2).  Unused when stacked."""
    dropout: float = 0.0
    """Dropout of the encoder and state MLP (the policy is deterministic; 0 by default)."""
    channels: int = 4
    """Input channels per frame: lanes, vehicles, off-road, ego footprint."""
    state_dim: int = 5
    """Ego state (x, y, u_x, u_y, v)."""
    action_dim: int = 2
    """Action (a0, a1)."""
    action_clip: float = 3.0
    """|normalised action| bound applied at inference, in standard deviations (PPUU: 3)."""

    def __post_init__(self):
        if self.frame_encoding not in ("stacked", "per-frame"):
            raise ValueError(f"PolicyConfig.frame_encoding: 'stacked' or 'per-frame', got "
                             f"{self.frame_encoding!r}")
        if self.nfeature < 4 or self.nfeature % 4:
            raise ValueError(f"PolicyConfig.nfeature must be a multiple of 4 and >= 4, got {self.nfeature}")
        if self.hidden < 1 or self.hidden_layers < 0 or self.n_cond < 1:
            raise ValueError("PolicyConfig: hidden and n_cond must be >= 1, hidden_layers >= 0")
        if not 0.0 <= self.dropout < 1.0 or not self.action_clip > 0:
            raise ValueError("PolicyConfig: dropout in [0, 1), action_clip > 0")

    @property
    def per_frame_channels(self) -> int:
        return self.frame_features or self.nfeature // 2

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> PolicyConfig:
        return config_from_dict(PolicyConfig, d, "policy config")


POLICY_PRESETS: dict[str, PolicyConfig] = {
    "tiny": PolicyConfig(nfeature=8, hidden=16, frame_encoding="per-frame", frame_features=4),
    # Sized for the speed targets (batch 1 <= 1.2 ms, batch 150 <= 30 ms per control step on 2 cores):
    # with per-frame features cached across steps a step encodes one 4 x 117 x 24 frame per agent.
    "cpu": PolicyConfig(nfeature=32, hidden=128, frame_encoding="per-frame", frame_features=8),
    "paper": PolicyConfig(nfeature=256, hidden=256, frame_encoding="stacked"),
}


def policy_config(preset: str, **overrides) -> PolicyConfig:
    """The preset's architecture (optionally with field overrides)."""
    if preset not in POLICY_PRESETS:
        raise ValueError(f"unknown policy preset {preset!r}; available: {', '.join(POLICY_PRESETS)}")
    return replace(POLICY_PRESETS[preset], **overrides)


class PolicyNet(NormalisedModule):
    """The deterministic policy (module docstring).  Shapes and units in the method docstrings."""

    def __init__(self, config: PolicyConfig, normaliser: Normaliser):
        super().__init__()
        self.config = config
        self.normaliser = normaliser
        c = config
        nf = c.nfeature
        self.feature_size = nf * FEATURE_H * FEATURE_W
        add_frame_encoder(self, c)
        self.state_encoder = MLP(c.n_cond * c.state_dim, nf, self.feature_size, layers=3, dropout=c.dropout)
        self.proj = nn.Linear(self.feature_size, c.hidden)
        layers: list[nn.Module] = []
        for _ in range(c.hidden_layers):
            layers += [nn.ReLU(), nn.Linear(c.hidden, c.hidden)]
        layers += [nn.ReLU(), nn.Linear(c.hidden, c.action_dim)]
        self.fc = nn.Sequential(*layers)
        self.register_normaliser(normaliser)

    @property
    def per_frame(self) -> bool:
        return self.config.frame_encoding == "per-frame"

    # -- encoding --------------------------------------------------------------------------------------
    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Per-frame features: frames (..., 4, 117, 24) in [0, 1] -> (..., c_f, 14, 3).  Per-frame only."""
        if not self.per_frame:
            raise ValueError("encode_frames: only a per-frame policy encodes frames one at a time")
        lead = frames.shape[:-3]
        out = self.frame_encoder(frames.reshape(-1, *frames.shape[-3:]))
        return out.view(*lead, *out.shape[1:])

    def inputs(self, frames: torch.Tensor) -> torch.Tensor:
        """What `from_inputs` takes for a window of frames (B, n_cond, 4, 117, 24) in [0, 1]: the per-frame
        features (per-frame) or the frames themselves (stacked)."""
        return self.encode_frames(frames) if self.per_frame else frames

    def from_inputs(self, inputs: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Normalised, unclamped action (B, 2) from `inputs(window)` (B, n_cond, ...) and raw ego states
        (B, n_cond, 5).  Differentiable w.r.t. both."""
        c = self.config
        b = states.shape[0]
        if states.dim() != 3 or states.shape[1] != c.n_cond or states.shape[2] != c.state_dim:
            raise ValueError(f"states: expected (B, {c.n_cond}, {c.state_dim}), got {tuple(states.shape)}")
        if inputs.shape[0] != b or inputs.shape[1] != c.n_cond:
            raise ValueError(f"inputs: expected ({b}, {c.n_cond}, ...), got {tuple(inputs.shape)}")
        if self.per_frame:
            h = self.mixer(inputs.flatten(1, 2))
        else:
            h = self.encoder(inputs.flatten(1, 2))
        zs = (states - self.state_mean) / self.state_std
        h = h.flatten(1) + self.state_encoder(zs.flatten(1))
        return self.fc(self.proj(h))

    def forward(self, frames: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Normalised, unclamped action (B, 2) of frames (B, n_cond, 4, 117, 24) in [0, 1] and raw states
        (B, n_cond, 5)."""
        c = self.config
        if frames.dim() != 5 or tuple(frames.shape[1:]) != (c.n_cond, c.channels, 117, 24):
            raise ValueError(f"frames: expected (B, {c.n_cond}, {c.channels}, 117, 24), got "
                             f"{tuple(frames.shape)}")
        return self.from_inputs(self.inputs(frames), states)

    def clamp_and_denormalise(self, a_n: torch.Tensor) -> torch.Tensor:
        """(..., 2) normalised -> raw physical actions after the +-action_clip clamp (inference)."""
        clip = self.config.action_clip
        return self.denormalise_actions(a_n.clamp(-clip, clip))

    @torch.no_grad()
    def act(self, frames: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Physical actions (B, 2) (a0 [m/s^2], a1 [rad/s]): forward, clamp to +-3 std, un-normalise."""
        return self.clamp_and_denormalise(self(frames, states))

    def macs_per_sample(self, new_frames_only: bool = False) -> dict[str, int]:
        """Multiply-accumulates of one `forward` per sample, by part: the encoder's convolutions
        ('encoder.net.0', ...; per-frame: 'frame_encoder.net.0' ... times the frames encoded, and
        'mixer'), 'state_encoder', 'proj', 'fc', and 'total'.  `new_frames_only`: a per-frame policy
        with a warm feature cache encodes one frame per step, not n_cond (`PolicyController`)."""
        c = self.config
        out: dict[str, int] = {}
        frames = 1 if (self.per_frame and new_frames_only) else c.n_cond
        hooks = []

        def count(name, m, _inp, res):
            if isinstance(m, nn.Conv2d):
                k = m.kernel_size[0] * m.kernel_size[1] * m.in_channels // m.groups
                n = res.shape[1] * res.shape[2] * res.shape[3] * k  # per image (a frame, per-frame)
                out[name] = out.get(name, 0) + n * (frames if name.startswith("frame_encoder") else 1)
            elif isinstance(m, nn.Linear):
                part = name.split(".")[0]
                out[part] = out.get(part, 0) + m.in_features * m.out_features

        for name, m in self.named_modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                hooks.append(m.register_forward_hook(lambda m, i, r, name=name: count(name, m, i, r)))
        try:
            with torch.no_grad():
                self(torch.zeros(1, c.n_cond, c.channels, 117, 24), torch.zeros(1, c.n_cond, c.state_dim))
        finally:
            for h in hooks:
                h.remove()
        out["total"] = sum(out.values())
        return out

    def parameter_counts(self) -> dict[str, int]:
        parts = {name: sum(p.numel() for p in child.parameters()) for name, child in self.named_children()}
        parts["total"] = sum(parts.values())
        return parts


def save_policy(path: str | os.PathLike, model: PolicyNet, provenance: dict | None = None,
                extra: dict | None = None) -> Path:
    """Write the policy's weights and JSON (config, normaliser, provenance).  -> the JSON path."""
    return checkpoints.save_module(path, model, kind=KIND, config=model.config.to_dict(),
                                   normaliser=model.normaliser.to_dict(), provenance=provenance, extra=extra)


def load_policy(path: str | os.PathLike, device: str | torch.device = "cpu") -> PolicyNet:
    """The policy a checkpoint describes, weights loaded, in eval mode (`CheckpointError` on a bad file)."""
    return checkpoints.load_model(path, kind=KIND, config_type=PolicyConfig, build=PolicyNet, device=device)


def shipped_policy(method: str, seed: int = 1) -> Path:
    """ppuu/assets/policy/METHOD-cpu-sSEED.safetensors; a clear error naming what exists (the methods
    themselves are listed in ppuu.control.catalog, which this package does not import)."""
    from ppuu import checkpoint_ref

    return checkpoint_ref.shipped_path("policy", checkpoint_ref.shipped("policy", method, seed))
