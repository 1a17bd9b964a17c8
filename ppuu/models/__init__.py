"""Learned forward models of the environment (paper §3): CFM, CFM-KM and DFM-KM.

The stable API (docs/world-models.md):

* `ForwardModelConfig`, `PRESETS`, `model_config(preset, variant)`, `train_config(preset)`;
* `ForwardModel(config, normaliser)` with `unroll(...) -> Rollout`, `window(...)` + `step(...) ->
  StepOutput` (one step at a time), `mc_dropout()`, `parameter_counts()`;
* `save_forward_model(path, model, provenance)` / `load_forward_model(path)` (ppuu.checkpoints);
* `shipped_checkpoint(name)`: the path of a checkpoint shipped in ppuu/assets/forward;
* blocks (`ConvEncoder`, `MLP`, ...) for the policies built on the same encoder.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ppuu import checkpoints
from ppuu.models.blocks import MLP, ConvEncoder, ImageDecoder, StateHead, UNet, mc_dropout
from ppuu.models.config import (
    PRESETS,
    VARIANTS,
    ForwardModelConfig,
    Preset,
    TrainConfig,
    model_config,
    train_config,
)
from ppuu.models.forward import ForwardModel, Rollout, StepOutput, Window

KIND = "forward-model"
"""The checkpoint kind of forward models."""

ASSETS = Path(__file__).resolve().parents[1] / "assets" / "forward"
"""Where the shipped forward-model checkpoints live (package data)."""

__all__ = [
    "ASSETS", "KIND", "MLP", "PRESETS", "VARIANTS", "ConvEncoder", "ForwardModel", "ForwardModelConfig",
    "ImageDecoder", "Preset", "Rollout", "StateHead", "StepOutput", "TrainConfig", "UNet", "Window",
    "load_forward_model", "mc_dropout", "model_config", "save_forward_model", "shipped_checkpoint",
    "train_config",
]


def save_forward_model(path: str | os.PathLike, model: ForwardModel, provenance: dict | None = None,
                       extra: dict | None = None) -> Path:
    """Write the model's weights and JSON (config, normaliser, provenance).  -> the JSON path."""
    return checkpoints.save_module(path, model, kind=KIND, config=model.config.to_dict(),
                                   normaliser=model.normaliser.to_dict(), provenance=provenance, extra=extra)


def load_forward_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> ForwardModel:
    """The model a checkpoint describes, weights loaded, in eval mode.

    Raises `ppuu.checkpoints.CheckpointError` (a ValueError, one line naming the file) on a missing file,
    a malformed config or normaliser, or weights that do not fit the config.
    """
    return checkpoints.load_model(path, kind=KIND, config_type=ForwardModelConfig, build=ForwardModel,
                                  device=device)


def shipped_checkpoint(name: str) -> Path:
    """ppuu/assets/forward/NAME.safetensors (e.g. 'dfm-km-cpu'); a clear error naming what exists."""
    from ppuu import checkpoint_ref

    return checkpoint_ref.shipped_path("forward-model", name)
