"""Reinforcement learning on `cosim/I80-v0`: the project's per-frame raster encoder as a features
extractor for stable-baselines3 (`pip install -e ".[rl]"`).

    import gymnasium as gym
    from stable_baselines3 import PPO
    from cosim.learn import rl
    env = gym.make("cosim.runtime.env:cosim/I80-v0", config={"observation": {"type": "image+vector"},
                                                     "normalise_actions": True, "reward": {"speed": 1.0}})
    model = PPO("MultiInputPolicy", env, policy_kwargs=rl.policy_kwargs(pretrained="cfm-km-pl"))

`RasterEncoder` is plain torch (no SB3): the frame encoder of the `cpu` policies (`ppuu.models.policy`,
per-frame encoding), i.e. one `ConvEncoder` shared by the stacked frames, each (4, 117, 24) -> (c_f, 14, 3),
then the policy's 1x1 `mixer` over the frames' features, a Linear layer to `features_dim` and, for an
"image+vector" observation, a small MLP of the vector concatenated to it:

    image (B, 4k, 117, W) in [0, 1]  --crop to 24 columns-->  k frames (4, 117, 24)
      --frame_encoder (shared)-->  (B, k * c_f, 14, 3)  --mixer 1x1-->  (B, nf, 14, 3)
      --LeakyReLU, flatten, Linear, ReLU-->  (B, features_dim)   [++ MLP(vector) (B, vector_features)]

`pretrained` copies the frame encoder's weights from a shipped policy (a method name such as
'cfm-km-pl': ppuu/assets/policy/cfm-km-pl-cpu-s1) or a policy checkpoint path, and takes its sizes
(nfeature 32, c_f 8: 4.6 k parameters in the frame encoder); `freeze` keeps them fixed.  With k = 4 frames
the extractor has about 0.2 M parameters, where SB3's MultiInputPolicy flattens the env's default
observation into a 28.8 M-parameter MLP.

`I80FeaturesExtractor` (SB3's `BaseFeaturesExtractor` around `RasterEncoder`) is built on first access, so
importing this module does not import SB3, and `import cosim` imports neither.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ppuu.models.blocks import FEATURE_H, FEATURE_W, ConvEncoder

RASTER_CHANNELS = 4
"""Channels of one raster: lanes, vehicles, off-road, ego footprint."""
RASTER_ROWS, RASTER_COLUMNS = 117, 24


def _policy_checkpoint(pretrained: str) -> Path:
    """The checkpoint of `pretrained`: a path to a policy checkpoint, or a shipped method ('cfm-km-pl',
    seed 1; 'cfm-km-pl-s2' for another seed)."""
    p = Path(pretrained)
    if p.suffix in (".json", ".safetensors") or p.parent != Path("."):
        return p
    from ppuu.models.policy import shipped_policy

    method, _, seed = pretrained.rpartition("-s")
    if method and seed.isdigit():
        return shipped_policy(method, int(seed))
    return shipped_policy(pretrained)


class RasterEncoder(nn.Module):
    """Image (and vector) observation -> features (module docstring).

    frames: rasters k stacked in the image (4k channels); width: its columns (24, or more of zero padding
    on both sides, cropped away); vector_dim: entries of a vector observation (0: none)."""

    def __init__(self, frames: int, width: int = 36, vector_dim: int = 0, features_dim: int = 128,
                 vector_features: int = 64, nfeature: int = 32, frame_features: int = 8,
                 pretrained: str | None = None, freeze: bool = False) -> None:
        super().__init__()
        state = None
        if pretrained is not None:
            from ppuu.models.policy import load_policy

            policy = load_policy(_policy_checkpoint(pretrained))
            if not policy.per_frame:
                raise ValueError(f"pretrained {pretrained!r}: a per-frame policy is needed (its frame "
                                 f"encoder), this one is {policy.config.frame_encoding}")
            nfeature, frame_features = policy.config.nfeature, policy.config.per_frame_channels
            state = policy.frame_encoder.state_dict()
        if width < RASTER_COLUMNS or (width - RASTER_COLUMNS) % 2:
            raise ValueError(f"RasterEncoder: width {width}: 24 or more, padded equally on both sides")
        self.frames, self.width, self.vector_dim = frames, width, vector_dim
        self.frame_encoder = ConvEncoder(RASTER_CHANNELS, (nfeature // 4, nfeature // 2, frame_features), 0.0)
        """The policies' per-frame encoder (same module name and shapes as `PolicyNet.frame_encoder`)."""
        if state is not None:
            self.frame_encoder.load_state_dict(state)
        if freeze:
            self.frame_encoder.requires_grad_(False)
        self.mixer = nn.Conv2d(frames * frame_features, nfeature, 1)
        self.head = nn.Sequential(nn.LeakyReLU(0.2), nn.Flatten(),
                                  nn.Linear(nfeature * FEATURE_H * FEATURE_W, features_dim), nn.ReLU())
        self.vector_head = (nn.Sequential(nn.Linear(vector_dim, vector_features), nn.ReLU(),
                                          nn.Linear(vector_features, vector_features), nn.ReLU())
                            if vector_dim else None)
        self.out_dim = features_dim + (vector_features if vector_dim else 0)
        """Features per sample that `forward` returns."""

    def forward(self, image: torch.Tensor, vector: torch.Tensor | None = None) -> torch.Tensor:
        """image (B, 4k, 117, W): uint8 in [0, 255] or float in [0, 1] (SB3 divides by 255); vector
        (B, vector_dim) float -> features (B, out_dim)."""
        b = image.shape[0]
        if tuple(image.shape[1:]) != (RASTER_CHANNELS * self.frames, RASTER_ROWS, self.width):
            raise ValueError(f"image: expected (B, {RASTER_CHANNELS * self.frames}, {RASTER_ROWS}, "
                             f"{self.width}), got {tuple(image.shape)}")
        if image.dtype == torch.uint8:
            image = image.float() / 255.0
        pad = (self.width - RASTER_COLUMNS) // 2
        frames = image[..., pad : pad + RASTER_COLUMNS].reshape(b * self.frames, RASTER_CHANNELS, RASTER_ROWS,
                                                                RASTER_COLUMNS)
        h = self.frame_encoder(frames)  # (B * k, c_f, 14, 3)
        h = self.head(self.mixer(h.reshape(b, -1, FEATURE_H, FEATURE_W)))
        if self.vector_head is None:
            return h
        if vector is None or tuple(vector.shape) != (b, self.vector_dim):
            got = None if vector is None else tuple(vector.shape)
            raise ValueError(f"vector: expected ({b}, {self.vector_dim}), got {got}")
        return torch.cat([h, self.vector_head(vector.float())], dim=1)


def encoder_for_space(observation_space, **kwargs) -> RasterEncoder:
    """A `RasterEncoder` sized for an env's observation space: an image Box (4k, 117, W) or a Dict with
    'image' (and 'vector'); kwargs: RasterEncoder's (features_dim, pretrained, ...)."""
    from gymnasium import spaces

    if isinstance(observation_space, spaces.Dict):
        if "image" not in observation_space.spaces:
            raise ValueError(f"RasterEncoder needs an 'image' observation (config observation type 'image' "
                             f"or 'image+vector'), got keys {list(observation_space.spaces)}")
        image = observation_space["image"]
        vector = observation_space.spaces.get("vector")
    else:
        image, vector = observation_space, None
    shape = tuple(image.shape)
    if len(shape) != 3 or shape[0] % RASTER_CHANNELS or shape[1] != RASTER_ROWS:
        raise ValueError(f"RasterEncoder: an image of (4k, {RASTER_ROWS}, W) expected, got {shape}")
    vector_dim = int(vector.shape[0]) if vector is not None else 0
    return RasterEncoder(shape[0] // RASTER_CHANNELS, shape[2], vector_dim, **kwargs)


def _sb3_extractor() -> type:
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class I80FeaturesExtractor(BaseFeaturesExtractor):
        """SB3's features extractor of `RasterEncoder` (kwargs: RasterEncoder's, through
        `policy_kwargs(...)` or features_extractor_kwargs)."""

        def __init__(self, observation_space, **kwargs) -> None:
            encoder = encoder_for_space(observation_space, **kwargs)
            super().__init__(observation_space, encoder.out_dim)
            self.encoder = encoder

        def forward(self, observations) -> torch.Tensor:
            if isinstance(observations, dict):
                return self.encoder(observations["image"], observations.get("vector"))
            return self.encoder(observations)

    I80FeaturesExtractor.__module__ = __name__
    I80FeaturesExtractor.__qualname__ = "I80FeaturesExtractor"
    return I80FeaturesExtractor


def extractor_class() -> type:
    """`I80FeaturesExtractor`, made (importing SB3) on first use; it pickles by reference
    (cosim.learn.rl.I80FeaturesExtractor), so a saved SB3 model loads."""
    cls = globals().get("I80FeaturesExtractor")
    if cls is None:
        cls = globals()["I80FeaturesExtractor"] = _sb3_extractor()
    return cls


def __getattr__(name: str):
    if name == "I80FeaturesExtractor":
        return extractor_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def policy_kwargs(net_arch=None, **extractor_kwargs) -> dict:
    """SB3 `policy_kwargs` that put `I80FeaturesExtractor` under a policy (CnnPolicy for an "image"
    observation, MultiInputPolicy for "image+vector"); extractor_kwargs: RasterEncoder's (features_dim,
    vector_features, pretrained, freeze); net_arch: SB3's (default: two layers of 64 for pi and vf)."""
    out = {"features_extractor_class": extractor_class(), "features_extractor_kwargs": extractor_kwargs}
    if net_arch is not None:
        out["net_arch"] = net_arch
    return out
