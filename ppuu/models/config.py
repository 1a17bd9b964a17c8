"""Configuration of the forward models and their presets.

Three variants of one network family (paper §3, "World modeling"; reference digest §3):

* ``cfm``    (Coupled Forward Model): images + ego states + actions -> next image and next ego state;
* ``cfm-km`` (Coupled, with the Kinematic Model): images + ego states, conditioned on the kinematic
  model's next ego state -> next image (the ego state itself comes from ppuu.kinematics);
* ``dfm-km`` (Decoupled): images only -> next image; no ego input at all.

Presets (`PRESETS`):

* ``tiny``  : a few thousand parameters' worth of layers, for tests (a training step takes milliseconds);
* ``cpu``   : trains to something useful on this 2-core machine in <= 30 minutes on 1-2 threads.  It
  deviates from the reference in two documented ways: ``frame_encoding="per-frame"`` encodes each frame
  once with a shared conv stack and mixes the 20 per-frame feature maps with a 1x1 convolution, so an
  autoregressive unroll encodes only the newly predicted frame per step (the features of the older
  frames are reused) instead of re-encoding the whole 60-channel stack; and ``image_residual="logit"``
  adds the decoder output to the *logit* of the last frame, so the untrained model starts at
  copy-last-frame (with the reference's sigmoid(dec + img), 150 steps on synthetic scenes still predict
  no vehicles at all: vehicle-channel MSE 0.034 against 0.020 with the logit form, copy-last 0.035);
  and ``zero_init_inputs``: the state and conditioning MLPs' last layers start at zero (docs/world-models.md:
  with the reference's initialisation, 30 minutes of CFM-KM beat copy-last-frame by 3 %, DFM-KM, which has
  no ego input, by 22 %);
* ``paper`` : the reference sizes (nfeature 256, 20 + 20 frames, batch 64, stacked 60-channel encoder).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

VARIANTS = ("cfm", "cfm-km", "dfm-km")
"""The three forward-model variants of the paper."""

FRAME_ENCODINGS = ("stacked", "per-frame")
IMAGE_RESIDUALS = ("sigmoid", "logit")
PRIORS = ("last", "constant-velocity")


def config_from_dict(cls, d: dict, what: str):
    """`cls(**d)` for a frozen config dataclass, refusing fields it does not have (a checkpoint written by
    other code) with one line naming them; `what` names the config in that line."""
    unknown = sorted(set(d) - {f.name for f in fields(cls)})
    if unknown:
        raise ValueError(f"{what}: unknown field(s) {', '.join(unknown)}")
    return cls(**d)


@dataclass(frozen=True)
class ForwardModelConfig:
    """Architecture of one forward model (everything needed to rebuild it from a checkpoint's JSON)."""

    variant: str = "cfm-km"
    """'cfm', 'cfm-km' or 'dfm-km' (module docstring)."""
    nfeature: int = 256
    """Channels of the 14x3 feature map and width of every MLP (reference: 256)."""
    n_cond: int = 20
    """Context frames (and states) the model sees [frames of 0.1 s]."""
    nz: int = 32
    """Dimension of the stochastic latent z (reference: 32)."""
    dropout: float = 0.1
    """Dropout probability of every dropout layer (reference: 0.1); also the MC-dropout rate."""
    z_dropout: float = 0.5
    """Probability, per sample and step, of drawing z from the N(0, I) prior instead of the posterior
    during latent-phase training (reference: 0.5)."""
    frame_encoding: str = "stacked"
    """'stacked': one conv stack over the n_cond*3 stacked channels (reference); 'per-frame': a shared
    conv stack per frame, features reused along an unroll, mixed by a 1x1 conv (the cpu deviation)."""
    frame_features: int = 0
    """Channels per frame of the per-frame encoder's output (0: nfeature // 2).  Unused when stacked."""
    image_residual: str = "sigmoid"
    """'sigmoid': img' = sigmoid(dec(h) + img_last), the reference's; 'logit': img' = sigmoid(dec(h) +
    logit(img_last)), so a zero decoder output copies the last frame (a deviation, see the presets)."""
    zero_init_inputs: bool = False
    """Start the last layers of the state and conditioning MLPs at zero, so the untrained model ignores
    the ego input and learns to use it (a deviation, see the presets); the reference initialises them
    like every other layer."""
    prior: str = "last"
    """The frame each step's decoder output is added to (through `image_residual`): 'last', the window's
    last frame (the reference); 'constant-velocity' (DFM-KM only, beyond the paper), the constant-velocity
    extrapolation of the other vehicles rendered at the step's reference pose, given to `unroll` as
    `priors`.  With 'logit' and a zero decoder output the model then predicts constant velocity, which
    at this training scale no learned model beats (docs/world-models.md): the network learns a correction
    to it.  Its decoder's last layer starts at zero, so the untrained model is constant velocity."""
    channels: int = 3
    """Image channels the model predicts: lanes, vehicles, off-road."""
    rows: int = 117
    """Image rows (row 0 ahead of the ego)."""
    cols: int = 24
    """Image columns (column 0 on the ego's left)."""
    state_dim: int = 5
    """Ego state (x, y, u_x, u_y, v)."""
    action_dim: int = 2
    """Ego action (a0, a1)."""

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"ForwardModelConfig.variant: one of {', '.join(VARIANTS)}, "
                             f"got {self.variant!r}")
        if self.frame_encoding not in FRAME_ENCODINGS:
            raise ValueError(f"ForwardModelConfig.frame_encoding: one of {', '.join(FRAME_ENCODINGS)}, "
                             f"got {self.frame_encoding!r}")
        if self.image_residual not in IMAGE_RESIDUALS:
            raise ValueError(f"ForwardModelConfig.image_residual: one of {', '.join(IMAGE_RESIDUALS)}, "
                             f"got {self.image_residual!r}")
        if self.prior not in PRIORS:
            raise ValueError(f"ForwardModelConfig.prior: one of {', '.join(PRIORS)}, got {self.prior!r}")
        if self.prior != "last" and self.variant != "dfm-km":
            raise ValueError(f"ForwardModelConfig.prior {self.prior!r}: dfm-km only (its frames follow the "
                             f"reference poses, where the extrapolation is rendered), not {self.variant}")
        if self.prior != "last" and self.image_residual != "logit":
            raise ValueError(f"ForwardModelConfig.prior {self.prior!r} needs image_residual 'logit' (a zero "
                             f"correction must give the prior back), got {self.image_residual!r}")
        if self.nfeature < 4 or self.nfeature % 4:
            raise ValueError(f"ForwardModelConfig.nfeature must be a multiple of 4 and >= 4, "
                             f"got {self.nfeature}")
        if self.n_cond < 1 or self.nz < 1:
            raise ValueError(f"ForwardModelConfig: n_cond and nz must be >= 1, got {self.n_cond}, {self.nz}")
        if not 0.0 <= self.dropout < 1.0 or not 0.0 <= self.z_dropout <= 1.0:
            raise ValueError(f"ForwardModelConfig: dropout in [0, 1) and z_dropout in [0, 1], got "
                             f"{self.dropout}, {self.z_dropout}")
        if (self.rows, self.cols) != (117, 24):
            # The conv/deconv geometry (117x24 -> 14x3 -> 118x24, cropped) is the reference's.
            raise ValueError(f"ForwardModelConfig: images must be 117x24, got {self.rows}x{self.cols}")

    @property
    def uses_states(self) -> bool:
        """Whether the model reads the ego states (CFM and CFM-KM)."""
        return self.variant != "dfm-km"

    @property
    def condition_dim(self) -> int:
        """Width of the per-step conditioning input: the action (CFM), the KM next state (CFM-KM), none."""
        return {"cfm": self.action_dim, "cfm-km": self.state_dim, "dfm-km": 0}[self.variant]

    @property
    def predicts_states(self) -> bool:
        """Whether the model has a learned state head (CFM only)."""
        return self.variant == "cfm"

    @property
    def per_frame_channels(self) -> int:
        return self.frame_features or self.nfeature // 2

    @property
    def uses_priors(self) -> bool:
        """Whether `unroll` needs prior frames (prior 'constant-velocity')."""
        return self.prior != "last"

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["prior"] == "last":  # the default, left out as checkpoints and runs from before it have it
            del d["prior"]
        return d

    @staticmethod
    def from_dict(d: dict) -> ForwardModelConfig:
        return config_from_dict(ForwardModelConfig, d, "forward-model config")


@dataclass(frozen=True)
class TrainConfig:
    """The training schedule (reference: deterministic phase, then the latent phase warm-started from it)."""

    batch_size: int = 64
    """Samples per step (reference: 64)."""
    n_pred: int = 20
    """Predicted frames per training sample, unrolled autoregressively (reference: 20)."""
    lr: float = 1e-4
    """Adam learning rate (reference: 1e-4)."""
    grad_clip: float = 5.0
    """Gradient-norm clip (reference: 5)."""
    beta: float = 1e-6
    """Weight of the KL term in the latent phase (reference: 1e-6)."""
    deterministic_steps: int = 400_000
    """Steps of the deterministic phase (z = 0, no posterior)."""
    latent_steps: int = 400_000
    """Steps of the latent phase (posterior z with z-dropout, KL)."""
    val_every: int = 2000
    """Validate (and write a checkpoint) every this many steps."""
    val_samples: int = 64
    """Samples of the fixed validation batch."""
    val_pred: int = 20
    """Frames unrolled at validation."""
    minutes_latent_fraction: float = 0.5
    """With a time budget, the share of it given to the latent phase (the switch happens at the earlier
    of deterministic_steps and (1 - this) of the budget)."""
    vehicle_weight: float = 1.0
    """Weight of the vehicle channel in the image loss (the others weigh 1; the loss is the weighted mean
    over channels, so 1 is the reference's plain pixel mean).  The vehicle channel is what the consumers
    need and a few percent of the pixels: up-weighting it keeps the loss from being spent on the road,
    which copy-last already predicts."""

    def __post_init__(self):
        if self.batch_size < 1 or self.n_pred < 1 or self.val_pred < 1 or self.val_samples < 1:
            raise ValueError("TrainConfig: batch_size, n_pred, val_pred and val_samples must be >= 1")
        if self.deterministic_steps < 0 or self.latent_steps < 0 or self.val_every < 1:
            raise ValueError("TrainConfig: steps must be >= 0 and val_every >= 1")
        if not 0.0 <= self.minutes_latent_fraction <= 1.0:
            raise ValueError("TrainConfig.minutes_latent_fraction must lie in [0, 1]")
        if not (self.vehicle_weight > 0.0 and math.isfinite(self.vehicle_weight)):
            raise ValueError(f"TrainConfig.vehicle_weight must be finite and > 0, got {self.vehicle_weight}")

    @property
    def total_steps(self) -> int:
        return self.deterministic_steps + self.latent_steps

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> TrainConfig:
        return config_from_dict(TrainConfig, d, "training config")


@dataclass(frozen=True)
class Preset:
    """A named pair of architecture (without the variant) and schedule."""

    model: ForwardModelConfig
    """Architecture; the variant is set by `model_config`."""
    train: TrainConfig
    """Training schedule."""


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        ForwardModelConfig(nfeature=8, nz=4, frame_encoding="per-frame", frame_features=4),
        TrainConfig(batch_size=4, n_pred=3, lr=1e-2, deterministic_steps=150, latent_steps=50, val_every=100,
                    val_samples=4, val_pred=3),
    ),
    # Sized from measured costs on this machine (docs/world-models.md): with per-frame encoding, nf 64 at
    # batch 16 and 10 predicted frames is ~0.5 s per step on one idle core (nf 32: 0.35 s), ~1 s when the
    # cores are shared, so 30 minutes give ~2-3k steps; the learning rate is raised from the reference's
    # 1e-4 (tuned for 400k steps) because the budget is ~100x shorter.
    "cpu": Preset(
        ForwardModelConfig(nfeature=64, nz=32, frame_encoding="per-frame", frame_features=16,
                           image_residual="logit", zero_init_inputs=True),
        TrainConfig(batch_size=16, n_pred=10, lr=1e-3, grad_clip=5.0, deterministic_steps=2400,
                    latent_steps=1600, val_every=200, val_samples=64, val_pred=30,
                    minutes_latent_fraction=0.4),
    ),
    "paper": Preset(
        ForwardModelConfig(nfeature=256, nz=32, frame_encoding="stacked"),
        TrainConfig(batch_size=64, n_pred=20, lr=1e-4, grad_clip=5.0, deterministic_steps=400_000,
                    latent_steps=400_000, val_every=2000, val_samples=64, val_pred=20),
    ),
}


def model_config(preset: str, variant: str, **overrides) -> ForwardModelConfig:
    """The preset's architecture for one variant (optionally with field overrides)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; available: {', '.join(PRESETS)}")
    return replace(PRESETS[preset].model, variant=variant, **overrides)


def train_config(preset: str, **overrides) -> TrainConfig:
    """The preset's training schedule (optionally with field overrides)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; available: {', '.join(PRESETS)}")
    return replace(PRESETS[preset].train, **overrides)
