"""Model checkpoints without pickles: weights in safetensors, everything else in a JSON file beside them.

A checkpoint is a pair ``NAME.safetensors`` + ``NAME.json``.  The JSON holds:

* ``format``: "ppuu-checkpoint/1";
* ``kind``: what the weights are ("forward-model", "policy", "train-state", ...), checked on load;
* ``config``: the dict that rebuilds the module (its dataclass's `to_dict`);
* ``normaliser``: `ppuu.batch.Normaliser.to_dict()` where the module uses one;
* ``provenance``: free-form facts (command, seed, data, training time, metrics, code version);
* ``tensors``: name -> {shape, dtype} of every stored tensor, and ``weights_sha256`` of the file.

Loading never unpickles (safetensors holds raw tensors only) and refuses, with one line naming the file:
a missing, unreadable or malformed JSON, weights that are not the ones the JSON describes (hash, names,
shapes, dtypes), and weights that do not fit the module the config builds (`load_state`).  The module is
generic: policies use it as the forward models do.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

# Naming and identity (the file pair, the weights' hash, the error) live in the torch-free
# `ppuu.checkpoint_ref`, so that flag checks can name checkpoints without importing torch; they are
# re-exported here, where every loader has found them.
from ppuu.checkpoint_ref import CheckpointError, paths, sha256_file

__all__ = ["FORMAT", "CheckpointError", "load", "load_model", "load_state", "paths", "read_meta", "save",
           "save_module", "sha256_file"]

FORMAT = "ppuu-checkpoint/1"


def _dtype_name(t: torch.Tensor) -> str:
    return str(t.dtype).removeprefix("torch.")


def save(path: str | os.PathLike, tensors: dict[str, torch.Tensor], *, kind: str, config: dict | None = None,
         normaliser: dict | None = None, provenance: dict | None = None, extra: dict | None = None) -> Path:
    """Write NAME.safetensors and NAME.json (each atomically: a temporary file, then a rename).

    -> the JSON path.  `extra` holds further JSON-serialisable fields (e.g. a training state's counters).
    """
    wpath, jpath = paths(path)
    wpath.parent.mkdir(parents=True, exist_ok=True)
    flat = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    tmp_w = wpath.with_name(wpath.name + ".tmp")
    # One metadata entry: safetensors writes its metadata map in hash order, which differs between
    # saves, so two entries made the same weights hash differently (and a policy's key with them).
    save_file(flat, str(tmp_w), metadata={"checkpoint": f"{FORMAT} {kind}"})
    os.chmod(tmp_w, 0o644)  # safetensors creates the file owner-only; checkpoints are shared data
    meta = {
        "format": FORMAT,
        "kind": kind,
        "config": config or {},
        "normaliser": normaliser,
        "provenance": provenance or {},
        **(extra or {}),
        "tensors": {k: {"shape": list(v.shape), "dtype": _dtype_name(v)} for k, v in flat.items()},
        "weights_sha256": sha256_file(tmp_w),
    }
    tmp_j = jpath.with_name(jpath.name + ".tmp")
    tmp_j.write_text(json.dumps(meta, indent=2, sort_keys=False) + "\n")
    os.replace(tmp_w, wpath)
    os.replace(tmp_j, jpath)
    return jpath


def read_meta(path: str | os.PathLike, kind: str | None = None) -> dict:
    """The checkpoint's JSON, checked for format and (if given) kind."""
    _, jpath = paths(path)
    try:
        meta = json.loads(jpath.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"{jpath}: checkpoint description not found") from exc
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{jpath}:{exc.lineno}: not valid JSON ({exc.msg})") from exc
    except UnicodeDecodeError as exc:
        raise CheckpointError(f"{jpath}: not valid JSON (not UTF-8 text at byte {exc.start})") from exc
    except OSError as exc:  # a directory, a symlink loop, no permission, an I/O error
        raise CheckpointError(f"{jpath}: cannot read ({exc.strerror or exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise CheckpointError(f"{jpath}: format: expected {FORMAT!r}, got {got!r}")
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"{jpath}: kind: expected {kind!r}, got {meta.get('kind')!r}")
    for field in ("tensors", "weights_sha256", "config"):
        if field not in meta:
            raise CheckpointError(f"{jpath}: missing field {field!r}")
    return meta


def load(path: str | os.PathLike, kind: str | None = None,
         device: str | torch.device = "cpu") -> tuple[dict[str, torch.Tensor], dict]:
    """-> (tensors, meta), after checking that the weights are the ones the JSON describes."""
    wpath, jpath = paths(path)
    meta = read_meta(path, kind)
    if not wpath.exists():
        raise CheckpointError(f"{wpath}: weights file not found (described by {jpath.name})")
    try:
        digest = sha256_file(wpath)
    except OSError as exc:
        raise CheckpointError(f"{wpath}: cannot read ({exc.strerror or exc})") from exc
    if digest != meta["weights_sha256"]:
        raise CheckpointError(f"{wpath}: sha256 {digest[:12]}... does not match weights_sha256 "
                              f"{str(meta['weights_sha256'])[:12]}... in {jpath.name} (weights and "
                              f"description come from different saves)")
    try:
        tensors = load_file(str(wpath), device=str(device))
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"{wpath}: unreadable safetensors file ({exc})") from exc
    described = meta["tensors"]
    if set(described) != set(tensors):
        extra = sorted(set(tensors) - set(described))[:3]
        missing = sorted(set(described) - set(tensors))[:3]
        raise CheckpointError(f"{wpath}: tensors differ from {jpath.name} (not described: {extra}, "
                              f"missing: {missing})")
    for k, t in tensors.items():
        d = described[k]
        if list(t.shape) != list(d.get("shape", [])) or _dtype_name(t) != d.get("dtype"):
            raise CheckpointError(f"{wpath}: tensor {k!r} is {list(t.shape)} {_dtype_name(t)}, "
                                  f"{jpath.name} says {d.get('shape')} {d.get('dtype')}")
    return tensors, meta


def load_state(module: nn.Module, tensors: dict[str, torch.Tensor], path: str | os.PathLike) -> None:
    """Load `tensors` into `module` strictly: every parameter/buffer of its state dict, same shapes.

    A mismatch means the JSON's config does not describe these weights: one line naming the file, the
    first differing names and shapes.
    """
    wpath, _ = paths(path)
    own = module.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    if missing or unexpected:
        raise CheckpointError(f"{wpath}: weights do not fit the configured model (config/weights mismatch): "
                              f"missing {missing[:3]}{' ...' if len(missing) > 3 else ''}, unexpected "
                              f"{unexpected[:3]}{' ...' if len(unexpected) > 3 else ''}")
    for k, v in own.items():
        if tuple(v.shape) != tuple(tensors[k].shape):
            raise CheckpointError(f"{wpath}: weights do not fit the configured model (config/weights "
                                  f"mismatch): {k} is {tuple(tensors[k].shape)} in the file, "
                                  f"{tuple(v.shape)} in the model")
    module.load_state_dict(tensors, strict=True)


def save_module(path: str | os.PathLike, module: nn.Module, *, kind: str, config: dict,
                normaliser: dict | None = None, provenance: dict | None = None,
                extra: dict | None = None) -> Path:
    """`save` of a module's state dict (parameters and persistent buffers)."""
    return save(path, module.state_dict(), kind=kind, config=config, normaliser=normaliser,
                provenance=provenance, extra=extra)


def load_model(path: str | os.PathLike, *, kind: str, config_type, build,
               device: str | torch.device = "cpu") -> nn.Module:
    """The model a (config, normaliser) checkpoint describes, weights loaded, in eval mode.

    config_type: a config dataclass with `from_dict`; build(config, normaliser) -> the module.  Raises
    `CheckpointError` (one line naming the file) on a missing file, a malformed config or normaliser, or
    weights that do not fit the config.
    """
    from ppuu.batch import Normaliser

    tensors, meta = load(path, kind=kind, device=device)
    _, jpath = paths(path)
    try:
        config = config_type.from_dict(meta["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{jpath}: config: {exc}") from exc
    try:
        normaliser = Normaliser.from_dict(meta.get("normaliser") or {})
    except ValueError as exc:
        raise CheckpointError(f"{jpath}: {exc}") from exc
    model = build(config, normaliser)
    load_state(model, tensors, path)
    return model.to(device).eval()
