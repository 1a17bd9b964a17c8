"""The forward model (world model) of PPUU in its three variants: CFM, CFM-KM and DFM-KM.

One network family (reference digest §3), the variant decides the inputs (config.py):

    h_x  = enc(last n_cond frames) [+ state_mlp(n_cond ego states)] [+ cond_mlp(condition)]
    h    = h_x + z_expander(z);   h = h + unet(h)
    img' = sigmoid(decoder(h) + img_last)                        (residual sigmoid image output)
    s'   = denormalise(normalise(s_last) + state_head(h))         (CFM only: residual state head)

The condition is the action (CFM), the kinematic model's next ego state, z-scored (CFM-KM; the ego state
of the window is that KM state, the network never predicts it), or nothing (DFM-KM: images only).

The latent z has a fixed N(0, I) prior; a posterior network q(z | h_x, next frame) is used in training
only, with z-dropout (per sample and step, z comes from the prior with probability config.z_dropout).
At inference z is zero or drawn from the prior.

**Units.** The public API takes and returns *raw* SI states (x, y [m], u_x, u_y, v [m/s]) and actions
(a0 [m/s^2], a1 [rad/s]), as `ppuu.batch.Batch` holds them; the model z-scores them with the
`Normaliser` it was built with (a checkpoint carries it).  Images are float in [0, 1], (3, 117, 24):
lanes, vehicles, off-road, row 0 ahead, column 0 on the ego's left (ppuu.raster_spec).

**Frames and the ego.** Every frame is centred on an ego pose.  For CFM and CFM-KM the predicted frame
t is centred on the ego state after the t+1-th action (predicted by the head for CFM, by the KM for
CFM-KM), as in the training data (target_frames="actual").  DFM-KM has no ego input: its context frames
are centred on the ego's past poses and its predicted frame t on the ego's *zero-action reference
trajectory* from the last context state, `ppuu.kinematics.reference_trajectory(state, T)[:, t]` (trained on
target_frames="reference"); so its prediction does not depend on the ego's actions, and the planner
places the ego inside it through the KM and C^km's masks shifted relative to those reference poses.

**Unrolling.** `unroll` is autoregressive: each predicted frame (and state) enters the n_cond window,
the oldest leaves.  It is differentiable w.r.t. the actions (CFM), the KM states or the actions that
produce them (CFM-KM), so policies and CFM-KM MPC can back-propagate through it.  `window` + `step` give
the same one step at a time (a policy loop that picks each action from the current window).  Without
autograd and with every module in eval mode (the MPC's environment predictors), `unroll` runs a leaner loop
of the same operations, `_unroll_inference`: the same bits, ~10 % less time.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import nn

from ppuu import kinematics
from ppuu.batch import Normaliser
from ppuu.models.blocks import (
    FEATURE_H,
    FEATURE_W,
    MLP,
    ConvEncoder,
    ImageDecoder,
    NormalisedModule,
    StateHead,
    UNet,
    add_frame_encoder,
    mc_dropout,
)
from ppuu.models.config import ForwardModelConfig

LOGIT_EPS = 1e-3
"""Clamp of the last frame's pixels before the logit residual (image_residual='logit')."""


@dataclass(frozen=True)
class Window:
    """The model's sliding context for B samples (oldest frame first)."""

    images: torch.Tensor
    """(B, n_cond, 3, 117, 24) float in [0, 1]."""
    states: torch.Tensor | None
    """(B, n_cond, 5) raw ego states; None for DFM-KM."""
    features: torch.Tensor | None
    """(B, n_cond, c_f, 14, 3) per-frame encodings (frame_encoding='per-frame'); None when stacked."""

    @property
    def last_image(self) -> torch.Tensor:
        """(B, 3, 117, 24)."""
        return self.images[:, -1]

    @property
    def last_state(self) -> torch.Tensor | None:
        """(B, 5) raw."""
        return None if self.states is None else self.states[:, -1]


@dataclass(frozen=True)
class StepOutput:
    """One predicted step."""

    image: torch.Tensor
    """(B, 3, 117, 24) the predicted next frame, float in [0, 1]."""
    state: torch.Tensor | None
    """(B, 5) raw next ego state: predicted (CFM), the KM's (CFM-KM); None for DFM-KM."""
    window: Window
    """The window shifted by one step (the prediction appended)."""
    kl: torch.Tensor | None
    """(B,) KL(q || N(0, I)) of the posterior, summed over z (training with targets only)."""


@dataclass(frozen=True)
class Rollout:
    """An autoregressive unroll of T steps."""

    images: torch.Tensor
    """(B, T, 3, 117, 24) float in [0, 1]."""
    states: torch.Tensor | None
    """(B, T, 5) raw ego states (CFM: predicted; CFM-KM: the KM's); None for DFM-KM."""
    kl: torch.Tensor | None
    """(B, T) per-step KL of the posterior (training with targets only)."""


class ForwardModel(NormalisedModule):
    """CFM / CFM-KM / DFM-KM (config.variant).  See the module docstring for inputs, outputs and units."""

    def __init__(self, config: ForwardModelConfig, normaliser: Normaliser):
        super().__init__()
        self.config = config
        self.normaliser = normaliser
        c = config
        nf = c.nfeature
        self.hidden = nf * FEATURE_H * FEATURE_W
        add_frame_encoder(self, c)
        if c.uses_states:
            self.state_encoder = MLP(c.n_cond * c.state_dim, nf, self.hidden, layers=3, dropout=c.dropout)
        if c.condition_dim:
            self.cond_encoder = MLP(c.condition_dim, nf, self.hidden, layers=3, dropout=c.dropout)
        if c.zero_init_inputs:
            # The z-scored ego states (heading components have std ~0.002-0.02, so a lane change is tens
            # of sigmas) add large random offsets to h through a fresh MLP; from zero, the model starts as
            # the images-only one and learns what the ego input adds.
            for mlp in (getattr(self, "state_encoder", None), getattr(self, "cond_encoder", None)):
                if mlp is not None:
                    nn.init.zeros_(mlp.net[-1].weight)
                    nn.init.zeros_(mlp.net[-1].bias)
        self.z_expander = nn.Linear(c.nz, self.hidden)
        self.unet = UNet(nf, c.dropout)
        self.decoder = ImageDecoder(nf, c.channels, c.dropout, c.rows)
        if c.uses_priors:
            # A zero correction: the untrained model predicts its prior frames (constant velocity).
            nn.init.zeros_(self.decoder.net[-1].weight)
            nn.init.zeros_(self.decoder.net[-1].bias)
        if c.predicts_states:
            self.state_head = StateHead(nf, c.state_dim, c.dropout)
        # Posterior q(z | h_x, next frame), training only.
        self.y_encoder = ConvEncoder(c.channels, (nf // 4, nf // 2, nf), c.dropout)
        self.z_network = MLP(self.hidden, nf, 2 * c.nz, layers=3, dropout=c.dropout)
        self.register_normaliser(normaliser)

    # -- one step ------------------------------------------------------------------------------------
    def window(self, context_images: torch.Tensor, context_states: torch.Tensor | None = None) -> Window:
        """The starting window from n_cond context frames (B, n_cond, 3, 117, 24) in [0, 1] and, for CFM
        and CFM-KM, ego states (B, n_cond, 5) raw (ignored by DFM-KM).  More than n_cond frames: the
        last n_cond are used."""
        c = self.config
        if context_images.dim() != 5 or tuple(context_images.shape[2:]) != (c.channels, c.rows, c.cols):
            raise ValueError(f"context_images: expected (B, T, {c.channels}, {c.rows}, {c.cols}), "
                             f"got {tuple(context_images.shape)}")
        if context_images.shape[1] < c.n_cond:
            raise ValueError(f"context_images: need {c.n_cond} frames, got {context_images.shape[1]}")
        images = context_images[:, -c.n_cond:]
        states = None
        if c.uses_states:
            if context_states is None:
                raise ValueError(f"{c.variant}: context_states (B, {c.n_cond}, 5) are required")
            if context_states.dim() != 3 or context_states.shape[-1] != c.state_dim or \
                    context_states.shape[1] < c.n_cond or context_states.shape[0] != images.shape[0]:
                raise ValueError(f"context_states: expected ({images.shape[0]}, >={c.n_cond}, "
                                 f"{c.state_dim}), got {tuple(context_states.shape)}")
            states = context_states[:, -c.n_cond:]
        features = None
        if c.frame_encoding == "per-frame":
            b, t = images.shape[:2]
            features = self.frame_encoder(images.reshape(b * t, *images.shape[2:])).view(
                b, t, c.per_frame_channels, FEATURE_H, FEATURE_W)
        return Window(images, states, features)

    def _encode(self, window: Window, condition: torch.Tensor | None) -> torch.Tensor:
        """h_x (B, nf, 14, 3): frames + states + condition, before z."""
        c = self.config
        b = window.images.shape[0]
        if c.frame_encoding == "stacked":
            h = self.encoder(window.images.flatten(1, 2))
        else:
            h = self.mixer(window.features.flatten(1, 2))
        shape = (b, c.nfeature, FEATURE_H, FEATURE_W)
        if c.uses_states:
            h = h + self.state_encoder(self.normalise_states(window.states).flatten(1)).view(shape)
        if c.condition_dim:
            h = h + self.cond_encoder(condition).view(shape)
        return h

    def _condition(self, condition: torch.Tensor | None, b: int) -> torch.Tensor | None:
        c = self.config
        if not c.condition_dim:
            if condition is not None:
                raise ValueError("dfm-km takes no condition (no action, no ego state)")
            return None
        what = "action (a0, a1)" if c.variant == "cfm" else "KM next state (x, y, u_x, u_y, v)"
        if condition is None or tuple(condition.shape) != (b, c.condition_dim):
            got = None if condition is None else tuple(condition.shape)
            raise ValueError(f"{c.variant}: condition must be the raw {what}, shape "
                             f"({b}, {c.condition_dim}); got {got}")
        return self.normalise_actions(condition) if c.variant == "cfm" else self.normalise_states(condition)

    def _check_prior(self, prior: torch.Tensor | None, b: int, steps: int | None = None) -> None:
        """Refuse prior frames (one step's (B, 3, 117, 24), or an unroll's (B, T, 3, 117, 24)) that the
        model does not take, or their absence where it needs them."""
        c = self.config
        if not c.uses_priors:
            if prior is not None:
                raise ValueError(f"{c.variant} (prior 'last') takes no prior frames")
            return
        want = (b, c.channels, c.rows, c.cols) if steps is None else (b, steps, c.channels, c.rows, c.cols)
        if prior is None or tuple(prior.shape) != want:
            got = None if prior is None else tuple(prior.shape)
            raise ValueError(f"{c.variant} with prior {c.prior!r}: prior frames {want} in [0, 1] are "
                             f"required (the constant-velocity extrapolation at the reference poses), "
                             f"got {got}")

    def step(self, window: Window, condition: torch.Tensor | None = None, z: torch.Tensor | None = None, *,
             target: torch.Tensor | None = None, generator: torch.Generator | None = None,
             prior_frame: torch.Tensor | None = None) -> StepOutput:
        """Predict one step from `window`.

        condition: CFM the raw action (B, 2); CFM-KM the raw KM next state (B, 5), i.e.
        kinematics.step(window.last_state, action); DFM-KM None.
        z: (B, nz) latent, None for zeros.  Ignored when `target` (B, 3, 117, 24), the true next frame, is
        given: then z comes from the posterior (reparameterised), replaced by a prior sample with
        probability config.z_dropout per sample, and the KL is returned (training).
        prior_frame: (B, 3, 117, 24) the frame the prediction is a correction of, for config.prior
        'constant-velocity' (required there, refused otherwise); else the window's last frame.
        """
        c = self.config
        b = window.images.shape[0]
        self._check_prior(prior_frame, b)
        cond = self._condition(condition, b)
        h = self._encode(window, cond)
        kl = None
        if target is not None:
            hy = self.y_encoder(target)
            mu, logvar = self.z_network((h + hy).flatten(1)).chunk(2, dim=1)
            std = torch.exp(0.5 * logvar)
            eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            z_post = mu + std * eps
            prior = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            drop = torch.rand((b, 1), generator=generator, device=mu.device) < c.z_dropout
            z = torch.where(drop, prior, z_post)
            lv = logvar.clamp(max=4.0)  # the reference clamps logvar for the KL only
            kl = 0.5 * (mu.pow(2) + lv.exp() - 1.0 - lv).sum(1)
        elif z is not None:
            if tuple(z.shape) != (b, c.nz):
                raise ValueError(f"z: expected ({b}, {c.nz}), got {tuple(z.shape)}")
        if z is not None:
            h = h + self.z_expander(z).view_as(h)
        else:
            # z = 0 still passes the expander's bias, exactly as an explicit zero vector would.
            h = h + self.z_expander.bias.view(1, -1).expand(b, -1).view_as(h)
        h = h + self.unet(h)
        last = window.last_image if prior_frame is None else prior_frame
        if c.image_residual == "logit":
            # eps keeps the logit of exact 0 / 1 pixels finite (+-6.9: sigmoid gives 1e-3 / 1 - 1e-3).
            last = torch.logit(last, eps=LOGIT_EPS)
        image = torch.sigmoid(self.decoder(h) + last)
        if c.predicts_states:
            state = self.denormalise_states(self.normalise_states(window.last_state) + self.state_head(h))
        elif c.variant == "cfm-km":
            state = condition
        else:
            state = None
        return StepOutput(image, state, self._shift(window, image, state), kl)

    def _shift(self, window: Window, image: torch.Tensor, state: torch.Tensor | None) -> Window:
        images = torch.cat([window.images[:, 1:], image.unsqueeze(1)], dim=1)
        states = None if state is None else torch.cat([window.states[:, 1:], state.unsqueeze(1)], dim=1)
        features = None
        if window.features is not None:
            f = self.frame_encoder(image).unsqueeze(1)
            features = torch.cat([window.features[:, 1:], f], dim=1)
        return Window(images, states, features)

    # -- unrolls -------------------------------------------------------------------------------------
    def unroll(self, context_images: torch.Tensor, context_states: torch.Tensor | None = None, *,
               actions: torch.Tensor | None = None, km_states: torch.Tensor | None = None,
               horizon: int | None = None, z: str | torch.Tensor = "zero",
               targets: torch.Tensor | None = None, generator: torch.Generator | None = None,
               priors: torch.Tensor | None = None) -> Rollout:
        """Autoregressive prediction of T steps.

        context_images (B, n_cond, 3, 117, 24) in [0, 1]; context_states (B, n_cond, 5) raw (CFM, CFM-KM).
        CFM: actions (B, T, 2) raw.  CFM-KM: km_states (B, T, 5) raw, or actions (B, T, 2) raw from which
        the KM states are rolled out (differentiably) from the last context state.  DFM-KM: horizon T.
        z: 'zero', 'prior' (N(0, I) samples from `generator`) or a (B, T, nz) tensor.
        targets (B, T, 3, 117, 24): the true frames, for training with the posterior (z is then ignored).
        priors (B, T, 3, 117, 24): the frames the steps correct, for config.prior 'constant-velocity'.
        """
        c = self.config
        window = self.window(context_images, context_states)
        b = window.images.shape[0]
        conds: torch.Tensor | None = None
        if c.variant == "cfm":
            if actions is None or actions.dim() != 3 or actions.shape[0] != b or actions.shape[2] != 2:
                got = None if actions is None else tuple(actions.shape)
                raise ValueError(f"cfm: actions (B={b}, T, 2) raw are required, got {got}")
            conds = actions
        elif c.variant == "cfm-km":
            if km_states is None:
                if actions is None:
                    raise ValueError("cfm-km: give km_states (B, T, 5) or actions (B, T, 2)")
                km_states = kinematics.rollout(window.last_state, actions)
            if km_states.dim() != 3 or km_states.shape[0] != b or km_states.shape[2] != c.state_dim:
                raise ValueError(f"cfm-km: km_states must be (B={b}, T, 5), got {tuple(km_states.shape)}")
            conds = km_states
        elif actions is not None or km_states is not None:
            raise ValueError("dfm-km takes no actions or ego states: its frames follow the reference "
                             "trajectory")
        T = conds.shape[1] if conds is not None else (targets.shape[1] if targets is not None else horizon)
        if T is None or T < 1:
            raise ValueError("dfm-km: horizon (>= 1) is required")
        if horizon is not None and horizon != T:
            raise ValueError(f"horizon {horizon} disagrees with the {T} steps of the conditions")
        if targets is not None and (targets.shape[0] != b or targets.shape[1] != T):
            raise ValueError(f"targets: expected ({b}, {T}, 3, 117, 24), got {tuple(targets.shape)}")
        self._check_prior(priors, b, T)
        zs = self._latents(z, b, T, window.images, generator) if targets is None else None
        if targets is None and not torch.is_grad_enabled() and not any(m.training for m in self.modules()):
            return self._unroll_inference(window, conds, zs, T, priors)
        images, states, kls = [], [], []
        for t in range(T):
            out = self.step(window, None if conds is None else conds[:, t], None if zs is None else zs[:, t],
                            target=None if targets is None else targets[:, t], generator=generator,
                            prior_frame=None if priors is None else priors[:, t])
            window = out.window
            images.append(out.image)
            if out.state is not None:
                states.append(out.state)
            if out.kl is not None:
                kls.append(out.kl)
        return Rollout(torch.stack(images, 1), torch.stack(states, 1) if states else None,
                       torch.stack(kls, 1) if kls else None)

    def _unroll_inference(self, window: Window, conds: torch.Tensor | None, zs: torch.Tensor | None,
                          T: int, priors: torch.Tensor | None = None) -> Rollout:
        """`unroll`'s loop for inference (no autograd, every module in eval mode): the same operations on
        the same operands as T calls of `step`, so the same bits, without their bookkeeping.

        What it leaves out (measured, docs/performance.md "MPC"): the (B, n_cond, 3, 117, 24) image window
        that `_shift` re-concatenates every step (per-frame encoding reads only its last frame; at B = 1
        a fresh 674 kB buffer, page-faulted in on every step), the eval-mode Dropout calls (identities),
        re-normalising the n_cond window states every step (each state is z-scored once: (s - mean) / std
        is exactly rounded, so the values are those `_encode` computes) and encoding the last frame,
        which no step reads."""
        c = self.config
        b = window.images.shape[0]
        shape = (b, c.nfeature, FEATURE_H, FEATURE_W)

        def layers(seq: nn.Sequential) -> list[nn.Module]:
            return [m for m in seq if not isinstance(m, (nn.Dropout, nn.Dropout2d))]

        def run(mods: list[nn.Module], x: torch.Tensor) -> torch.Tensor:
            for m in mods:
                x = m(x)
            return x

        stacked = c.frame_encoding == "stacked"
        enc = layers(self.encoder.net if stacked else self.frame_encoder.net)
        dec = layers(self.decoder.net)
        state_mlp = layers(self.state_encoder.net) if c.uses_states else None
        cond_mlp = layers(self.cond_encoder.net) if c.condition_dim else None
        z_bias = self.z_expander.bias.view(1, -1).expand(b, -1).view(shape)
        image_window, last, features = window.images, window.last_image, window.features
        raw = window.states
        nstates = None if raw is None else self.normalise_states(raw)
        images, states, pair = [], [], None
        for t in range(T):
            if stacked:
                h = run(enc, image_window.flatten(1, 2))
            else:
                h = self.mixer(features.flatten(1, 2))
            if state_mlp is not None:
                h = h + run(state_mlp, nstates.flatten(1)).view(shape)
            if cond_mlp is not None:
                cond = conds[:, t]
                cond = self.normalise_actions(cond) if c.variant == "cfm" else self.normalise_states(cond)
                h = h + run(cond_mlp, cond).view(shape)
            h = h + (z_bias if zs is None else self.z_expander(zs[:, t]).view_as(h))
            h = h + self.unet(h)
            if priors is not None:
                last = priors[:, t]
            base = torch.logit(last, eps=LOGIT_EPS) if c.image_residual == "logit" else last
            image = torch.sigmoid(run(dec, h)[:, :, : self.decoder.rows] + base)
            images.append(image)
            state = None
            if c.predicts_states:
                state = self.denormalise_states(nstates[:, -1] + self.state_head(h))
            elif c.variant == "cfm-km":
                state = conds[:, t]
            if state is not None:
                states.append(state)
                nstates = torch.cat([nstates[:, 1:], self.normalise_states(state).unsqueeze(1)], dim=1)
            if t == T - 1:
                break
            if stacked:
                image_window = torch.cat([image_window[:, 1:], image.unsqueeze(1)], dim=1)
                last = image_window[:, -1]
            else:
                features = torch.cat([features[:, 1:], run(enc, image).unsqueeze(1)], dim=1)
                # The step loop takes the logit of the window's last frame, a view whose B rows are not
                # adjacent, and torch's logit rounds some elements of such a view differently (its
                # vectorised loop runs per row); a row of a (B, 2, ...) buffer is a view of that kind.
                if pair is None:
                    pair = image.new_empty((b, 2, *image.shape[1:]))
                last = pair[:, 1]
                last.copy_(image)
        return Rollout(torch.stack(images, 1), torch.stack(states, 1) if states else None, None)

    def _latents(self, z, b: int, T: int, like: torch.Tensor, generator) -> torch.Tensor | None:
        nz = self.config.nz
        if isinstance(z, torch.Tensor):
            if tuple(z.shape) != (b, T, nz):
                raise ValueError(f"z: expected ({b}, {T}, {nz}), got {tuple(z.shape)}")
            return z
        if z == "zero":
            return None
        if z == "prior":
            return torch.randn((b, T, nz), generator=generator, device=like.device, dtype=like.dtype)
        raise ValueError(f"z: 'zero', 'prior' or a tensor, got {z!r}")

    # -- utilities -----------------------------------------------------------------------------------
    @contextlib.contextmanager
    def mc_dropout(self, enabled: bool = True) -> Iterator[ForwardModel]:
        """Dropout layers on (train mode) inside the block, for MC-dropout samples; see blocks.mc_dropout."""
        with mc_dropout(self, enabled):
            yield self

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part, the total, and those used at inference (all but the posterior)."""
        parts: dict[str, int] = {}
        for name, child in self.named_children():
            parts[name] = sum(p.numel() for p in child.parameters())
        total = sum(parts.values())
        posterior = parts.get("y_encoder", 0) + parts.get("z_network", 0)
        return {**parts, "total": total, "inference": total - posterior}
