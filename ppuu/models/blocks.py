"""Building blocks shared by the forward models (and by the policies built on them).

Geometry (reference digest §3): three Conv2d(k4, s2, p1) take a 117x24 raster to a 14x3 feature map
(117 -> 58 -> 29 -> 14, 24 -> 12 -> 6 -> 3); the decoder's three transposed convolutions take 14x3 back to
118x24, cropped to 117x24.  Every block takes and returns float tensors; shapes are in the docstrings.

Dropout layers are ordinary `nn.Dropout` / `nn.Dropout2d` modules, so `mc_dropout(model)` can switch
them (and only them) on at inference for MC-dropout uncertainty estimates.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

FEATURE_H = 14
"""Rows of the encoder's feature map."""
FEATURE_W = 3
"""Columns of the encoder's feature map."""


def _act() -> nn.Module:
    return nn.LeakyReLU(0.2, inplace=False)


class ConvEncoder(nn.Module):
    """(B, in_channels, 117, 24) -> (B, widths[2], 14, 3): three k4 s2 p1 convolutions with Dropout2d
    and LeakyReLU(0.2) between them (reference: 60 -> 64 -> 128 -> 256 channels)."""

    def __init__(self, in_channels: int, widths: tuple[int, int, int], dropout: float):
        super().__init__()
        c1, c2, c3 = widths
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, c1, 4, 2, 1),
            nn.Dropout2d(dropout), _act(),
            nn.Conv2d(c1, c2, 4, 2, 1),
            nn.Dropout2d(dropout), _act(),
            nn.Conv2d(c2, c3, 4, 2, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def add_frame_encoder(module: nn.Module, config) -> None:
    """The frame encoder shared by the forward models and the policy, registered on `module` under the
    names their checkpoints use: `encoder` (frame_encoding "stacked": the n_cond frames' channels
    stacked into one ConvEncoder, PPUU's) or `frame_encoder` + `mixer` (per-frame: each frame encoded
    alone to `per_frame_channels` maps, then a 1x1 convolution mixes the n_cond of them into nfeature).
    config: a ForwardModelConfig or PolicyConfig (nfeature, n_cond, channels, frame_encoding,
    per_frame_channels, dropout).  Called where each model built its own before, so parameters are
    created (and initialised from the RNG) in the same order."""
    c, nf = config, config.nfeature
    if c.frame_encoding == "stacked":
        module.encoder = ConvEncoder(c.n_cond * c.channels, (nf // 4, nf // 2, nf), c.dropout)
    else:
        module.frame_encoder = ConvEncoder(c.channels, (nf // 4, nf // 2, c.per_frame_channels), c.dropout)
        # Mixes the n_cond per-frame maps into one (the temporal part of the stacked encoder's first
        # layer, moved after the spatial convolutions so each frame is encoded only once).
        module.mixer = nn.Conv2d(c.n_cond * c.per_frame_channels, nf, 1)


class MLP(nn.Module):
    """(B, in) -> (B, out): Linear layers of width `hidden`, Dropout and LeakyReLU(0.2) between them."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, layers: int = 3, dropout: float = 0.0):
        super().__init__()
        mods: list[nn.Module] = []
        d = in_dim
        for _ in range(layers - 1):
            mods += [nn.Linear(d, hidden), nn.Dropout(dropout), _act()]
            d = hidden
        mods.append(nn.Linear(d, out_dim))
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class UNet(nn.Module):
    """Residual u-network on the feature map: (B, nf, 14, 3) -> (B, nf, 14, 3).

    Down: conv(4, s2, p1) to 7x1, conv((4, 1), s2, p1) to 3x2; an FC bottleneck 6nf -> nf -> 6nf; up
    through the mirrored transposed convolutions with additive skips from the down path.  The caller adds
    the output to its input (h + unet(h)), as the reference does.
    """

    def __init__(self, nf: int, dropout: float):
        super().__init__()
        self.down1 = nn.Conv2d(nf, nf, 4, 2, 1)  # 14x3 -> 7x1
        self.down2 = nn.Conv2d(nf, nf, (4, 1), 2, 1)  # 7x1 -> 3x2
        self.fc = nn.Sequential(nn.Linear(6 * nf, nf), nn.Dropout(dropout), _act(), nn.Linear(nf, 6 * nf))
        self.up2 = nn.ConvTranspose2d(nf, nf, (4, 1), 2, 1, output_padding=(1, 0))  # 3x2 -> 7x1
        self.up1 = nn.ConvTranspose2d(nf, nf, 4, 2, 1, output_padding=(0, 1))  # 7x1 -> 14x3
        self.drop = nn.Dropout2d(dropout)
        self.act = _act()

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        d1 = self.act(self.drop(self.down1(h)))
        d2 = self.act(self.drop(self.down2(d1)))
        b = self.fc(d2.flatten(1)).view_as(d2)
        u2 = self.act(self.drop(self.up2(self.act(b + d2))))
        return self.up1(u2 + d1)


class ImageDecoder(nn.Module):
    """(B, nf, 14, 3) -> (B, channels, 117, 24) logits offset: ConvT(k4, s2, p1) -> ConvT(k5, s2, p(0, 1))
    -> ConvT(k2, s2, p(0, 1)) gives 118x24, cropped to 117 rows."""

    def __init__(self, nf: int, channels: int, dropout: float, rows: int = 117):
        super().__init__()
        self.rows = rows
        self.net = nn.Sequential(
            nn.ConvTranspose2d(nf, nf // 2, 4, 2, 1),
            nn.Dropout2d(dropout), _act(),
            nn.ConvTranspose2d(nf // 2, nf // 4, 5, 2, (0, 1)),
            nn.Dropout2d(dropout), _act(),
            nn.ConvTranspose2d(nf // 4, channels, 2, 2, (0, 1)),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)[:, :, : self.rows]


class StateHead(nn.Module):
    """(B, nf, 14, 3) -> (B, state_dim) residual of the normalised state: a reducer (conv k4 s2 p1 to 7x1,
    conv (4, 1) s2 to 2x1) and an MLP 2nf -> nf -> nf -> state_dim."""

    def __init__(self, nf: int, state_dim: int, dropout: float):
        super().__init__()
        self.reducer = nn.Sequential(
            nn.Conv2d(nf, nf, 4, 2, 1), nn.Dropout2d(dropout), _act(),
            nn.Conv2d(nf, nf, (4, 1), (2, 1), 0), nn.Dropout2d(dropout), _act(),
        )
        self.mlp = MLP(2 * nf, nf, state_dim, layers=3, dropout=dropout)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.reducer(h).flatten(1))


_DROPOUT_TYPES = (nn.Dropout, nn.Dropout2d)


@contextlib.contextmanager
def mc_dropout(model: nn.Module, enabled: bool = True) -> Iterator[nn.Module]:
    """Keep the model's dropout layers active (train mode) inside the block, everything else as it is.

    For MC-dropout uncertainty (PPUU's uncertainty regulariser: n forward passes with dropout on, same
    inputs, variance across them).  The layers' previous modes are restored on exit.
    """
    layers = [m for m in model.modules() if isinstance(m, _DROPOUT_TYPES)]
    before = [m.training for m in layers]
    try:
        for m in layers:
            m.train(enabled)
        yield model
    finally:
        for m, mode in zip(layers, before, strict=True):
            m.train(mode)


class NormalisedModule(nn.Module):
    """A module that z-scores raw states (..., 5) and actions (..., 2) with a `ppuu.batch.Normaliser`.

    The statistics are non-persistent buffers, so `.to(device)` moves them while the state dict stays
    free of them: the checkpoint's JSON carries the normaliser, one source of truth.  Call
    `register_normaliser` once in `__init__`.
    """

    def register_normaliser(self, normaliser) -> None:
        f32 = torch.float32
        eps = normaliser.EPS
        self.register_buffer("state_mean", torch.tensor(normaliser.state_mean, dtype=f32), persistent=False)
        self.register_buffer("state_std", torch.tensor(normaliser.state_std, dtype=f32) + eps,
                             persistent=False)
        self.register_buffer("action_mean", torch.tensor(normaliser.action_mean, dtype=f32), persistent=False)
        self.register_buffer("action_std", torch.tensor(normaliser.action_std, dtype=f32) + eps,
                             persistent=False)

    def normalise_states(self, s: torch.Tensor) -> torch.Tensor:
        """(..., 5) raw -> z-scored."""
        return (s - self.state_mean) / self.state_std

    def denormalise_states(self, z: torch.Tensor) -> torch.Tensor:
        """(..., 5) z-scored -> raw (x, y [m], u_x, u_y, v [m/s])."""
        return z * self.state_std + self.state_mean

    def normalise_actions(self, a: torch.Tensor) -> torch.Tensor:
        """(..., 2) raw -> z-scored."""
        return (a - self.action_mean) / self.action_std

    def denormalise_actions(self, z: torch.Tensor) -> torch.Tensor:
        """(..., 2) z-scored -> raw (a0 [m/s^2], a1 [rad/s])."""
        return z * self.action_std + self.action_mean
