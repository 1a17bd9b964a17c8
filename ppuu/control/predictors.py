"""Environment predictors of the decoupled planner (DFM-KM MPC, ppuu.control.dfm_km_mpc): each predicts
the next T environment frames of each agent from its observation, centred on its zero-action reference
trajectory (`ppuu.kinematics.reference_trajectory`: keep speed and heading).

* `ConstantVelocityPredictor`: the other vehicles keep their speed and heading (no learning);
* `OraclePredictor`: the log's own future of the other vehicles (replay traffic only): an upper bound,
  labelled "oracle" wherever it appears;
* `LearnedDfmKmPredictor`: a DFM-KM forward model unrolled once per step (below);
* `ZeroActionPredictor`: a CFM-KM (conditioned on the reference states, as the paper's DFM-KM MPC does:
  "we simply use the CFM-KM, but we always run it with 0-actions") or a DFM-KM forward model, built
  from a model or a checkpoint, for scripts/table2.py's timings.

The first two render with the same rasteriser as the observations (ppuu.raster).  `make_predictor`
builds one from its name (PREDICTORS).

**The learned DFM-KM predictor** (a DFM-KM forward model unrolled once per step).
`--predictor dfm-km@CHECKPOINT` (`make_predictor`) builds a `LearnedDfmKmPredictor` from CHECKPOINT: a
path to a forward-model checkpoint (NAME.safetensors, NAME.json or the stem NAME) or the name of a
shipped one in ppuu/assets/forward (e.g. ``dfm-km@dfm-km-cpu``), optionally followed by ``#HASH``, the
first 12 hex digits of the weights' sha256: `canonical` appends it (the co-simulation puts the
canonical name in each episode's key, so results of a retrained checkpoint never mix with the old
ones), and a predictor built from a name with a hash refuses weights with another one.

How its frames relate to the ego the planner moves: the model sees the last n_cond observation frames
(lanes, vehicles, off-road; each centred on the ego's pose at that frame) and predicts T frames centred
on the ego's zero-action reference trajectory from its current state (`reference_trajectory`: keep
speed and heading), which is how its training targets were rendered (target_frames="reference").  The
planner receives exactly those reference poses with the frames, and C^km places the ego inside them
by the KM pose relative to each (detached) reference pose, as for the constant-velocity and oracle
predictors.  The prediction does not depend on the plan, so it runs once per step, in inference mode.

`dfm-km+map@CHECKPOINT` keeps only the model's vehicle channel and renders the lane and off-road
channels from the static map at the same reference poses (they do not move; the model's versions of
them blur over the horizon, and C^km's lane and off-road terms read them).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from ppuu import checkpoint_ref, checkpoints, kinematics
from ppuu.control.policy import resolve_fm
from ppuu.kinematics import reference_trajectory
from ppuu.models import ForwardModel, load_forward_model
from ppuu.observation import Neighbours, Observation
from ppuu.raster import StaticMap, render_static, render_vehicles
from ppuu.raster_spec import CH_LANES, CH_OFFROAD


class EnvironmentPredictor(Protocol):
    label: str
    needs_oracle: bool

    def predict(self, obs: Observation, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (reference states (n, T, 5), frames (n, T, 3, 117, 24) float in [0, 1]): frame t is the
        environment after t+1 steps, centred on reference state t."""


def render_future(static_map: StaticMap, ref: torch.Tensor, lengths: torch.Tensor, boxes: torch.Tensor,
                  valid: torch.Tensor) -> torch.Tensor:
    """Frames (n, T, 3, rows, cols) of vehicles `boxes` (n, T, m, 6) [valid (n, T, m)] seen from the
    reference poses ref (n, T, 5) of egos of length `lengths` (n,) [m]."""
    n, T = ref.shape[:2]
    heading = ref[..., 2:4]
    centre = ref[..., :2] + 0.5 * lengths[:, None, None] * heading
    c = centre.reshape(n * T, 2).to(torch.float32)
    h = heading.reshape(n * T, 2).to(torch.float32)
    static = render_static(static_map, c, h)  # (nT, 2, rows, cols)
    cars = render_vehicles(c, h, boxes.reshape(n * T, -1, 6).to(torch.float32), valid.reshape(n * T, -1))
    frames = torch.stack([static[:, 0], cars, static[:, 1]], dim=1)
    return frames.view(n, T, 3, *frames.shape[-2:])


def _boxes(centre: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> torch.Tensor:
    arr = np.concatenate([centre, heading, length[..., None], width[..., None]], axis=-1)
    return torch.from_numpy(arr.astype(np.float32))


class ConstantVelocityPredictor:
    """Other vehicles keep their current speed and heading."""

    label = "constant-velocity"
    needs_oracle = False

    def __init__(self, static_map: StaticMap, dt: float = kinematics.DT) -> None:
        self.static_map = static_map
        self.dt = dt

    def predict(self, obs: Observation, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        state = torch.from_numpy(np.asarray(obs.state, dtype=np.float64))
        ref = reference_trajectory(state, horizon)
        nb: Neighbours = obs.neighbours
        k = np.arange(1, horizon + 1, dtype=np.float64)[None, :, None, None] * self.dt
        centre = nb.centre[:, None] + (nb.speed[..., None] * nb.heading)[:, None] * k  # (n, T, m, 2)
        rep = lambda a: np.broadcast_to(a[:, None], (a.shape[0], horizon) + a.shape[1:])  # noqa: E731
        boxes = _boxes(centre, rep(nb.heading), rep(nb.length), rep(nb.width))
        valid = torch.from_numpy(np.array(rep(nb.valid)))
        return ref, render_future(self.static_map, ref, torch.from_numpy(obs.length), boxes, valid)


class OraclePredictor:
    """The log's future of the other vehicles (replay traffic only): an upper bound, not a method."""

    label = "oracle"
    needs_oracle = True

    def __init__(self, static_map: StaticMap) -> None:
        self.static_map = static_map

    def predict(self, obs: Observation, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        fut = obs.oracle_future
        if fut is None:
            raise ValueError("the oracle predictor needs obs.oracle_future (replay traffic only)")
        if fut.centre.shape[1] < horizon:
            raise ValueError(f"oracle future covers {fut.centre.shape[1]} steps, the plan needs {horizon}")
        state = torch.from_numpy(np.asarray(obs.state, dtype=np.float64))
        ref = reference_trajectory(state, horizon)
        sl = slice(0, horizon)
        boxes = _boxes(fut.centre[:, sl], fut.heading[:, sl], fut.length[:, sl], fut.width[:, sl])
        valid = torch.from_numpy(np.ascontiguousarray(fut.valid[:, sl]))
        return ref, render_future(self.static_map, ref, torch.from_numpy(obs.length), boxes, valid)


PREFIX = "dfm-km@"
"""Predictor names of the learned model start with this."""
MAP_PREFIX = "dfm-km+map@"
"""... or with this: the model's vehicle channel, the static channels rendered from the map."""


def _prefix(spec: str) -> str:
    return MAP_PREFIX if spec.startswith(MAP_PREFIX) else PREFIX


def is_learned(spec: str) -> bool:
    """Whether a predictor name refers to a learned forward model."""
    return spec.startswith((PREFIX, MAP_PREFIX))


class LearnedDfmKmPredictor:
    """EnvironmentPredictor backed by a DFM-KM forward model (z = 0: the mean-like
    deterministic prediction; the latent phase trains the model to be usable with z from the prior too)."""

    needs_oracle = False

    def __init__(self, model: ForwardModel, label: str = "dfm-km", static_map=None,
                 prior_map: StaticMap | None = None) -> None:
        if model.config.variant != "dfm-km":
            raise ValueError(f"{label}: the predictor needs a dfm-km forward model, got "
                             f"{model.config.variant}")
        if model.config.uses_priors and prior_map is None:
            raise ValueError(f"{label}: a model with prior {model.config.prior!r} needs the road's static "
                             f"map (its prior frames are rendered on it)")
        self.model = model.eval()
        self.label = label
        self.static_map = static_map
        """With a StaticMap, the lane and off-road channels are rendered from it (MAP_PREFIX)."""
        self.prior = ConstantVelocityPredictor(prior_map) if model.config.uses_priors else None
        """A model with prior 'constant-velocity' corrects that predictor's frames."""

    def predict(self, obs: Observation, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (reference states (n, T, 5) float64, frames (n, T, 3, 117, 24) float32 in [0, 1])."""
        n_cond = self.model.config.n_cond
        if obs.rasters.shape[1] < n_cond:
            raise ValueError(f"{self.label}: needs {n_cond} context frames, the observation has "
                             f"{obs.rasters.shape[1]}")
        state = torch.from_numpy(np.asarray(obs.state, dtype=np.float64))
        ref = reference_trajectory(state, horizon)
        rasters = np.ascontiguousarray(obs.rasters[:, -n_cond:, :3])
        images = torch.from_numpy(rasters).to(torch.float32).div_(255.0)
        priors = None
        if self.prior is not None:
            _, priors = self.prior.predict(obs, horizon)  # at the same reference poses
            # In bytes, as the training data render them (`EpisodeDataset.constant_velocity`).
            priors = torch.floor(priors.to(torch.float32) * 255.0 + 0.5).div_(255.0)
        with torch.inference_mode():  # no autograd bookkeeping at all (the frames are only read)
            extra = {} if priors is None else {"priors": priors}
            frames = self.model.unroll(images, horizon=horizon, **extra).images
        if self.static_map is not None:
            n = ref.shape[0]
            heading = ref[..., 2:4]
            length = torch.from_numpy(np.asarray(obs.length, np.float64))[:, None, None]
            centre = ref[..., :2] + 0.5 * length * heading  # the raster's centre (ppuu.raster_spec)
            static = render_static(self.static_map, centre.reshape(-1, 2).float(),
                                   heading.reshape(-1, 2).float())
            static = static.view(n, horizon, 2, *static.shape[-2:])
            frames = frames.clone()
            frames[:, :, CH_LANES] = static[:, :, 0]
            frames[:, :, CH_OFFROAD] = static[:, :, 1]
        return ref, frames


HASH_DIGITS = checkpoint_ref.NAME_DIGITS


def _split(spec: str) -> tuple[str, str]:
    """'dfm-km@NAME#HASH' -> (NAME, HASH or '')."""
    p = _prefix(spec)
    name = spec[len(p):] if spec.startswith(p) else spec
    name, _, digest = name.partition("#")
    return name, digest


def resolve(spec: str) -> Path:
    """The checkpoint path a 'dfm-km@...[#HASH]' name (or the part after '@') refers to."""
    name, _ = _split(spec)
    if not name:
        raise checkpoints.CheckpointError(f"predictor {spec!r}: expected dfm-km@CHECKPOINT (a path or a "
                                          f"shipped name)")
    return checkpoint_ref.locate("forward-model", name, label=f"predictor {spec!r}")


@functools.lru_cache(maxsize=4)
def _load(path: str, mtime_ns: int) -> ForwardModel:
    # Keyed by the file's mtime too, so a retrained checkpoint at the same path is reloaded.
    return load_forward_model(path)


def weights_hash(spec: str) -> str:
    """The first HASH_DIGITS hex digits of the weights' sha256 (`ppuu.checkpoint_ref`: the file's, which
    its JSON records), of a dfm-km forward model (another kind or variant is refused here, before any
    episode runs)."""
    path = resolve(spec)
    meta = checkpoints.read_meta(path, kind="forward-model")
    variant = meta["config"].get("variant") if isinstance(meta["config"], dict) else None
    if variant != "dfm-km":
        raise checkpoints.CheckpointError(f"predictor {spec!r}: {path.name} is a {variant} model; the "
                                          f"predictor needs a dfm-km one")
    return checkpoint_ref.resolve("forward-model", str(path)).name_hash


def canonical(spec: str) -> str:
    """'dfm-km@NAME' -> 'dfm-km@NAME#HASH' (the checkpoint must exist; a given hash must match; a shipped
    file is named by its stem however it was given)."""
    weights_hash(spec)  # exists, a dfm-km model
    ref = checkpoint_ref.resolve("forward-model", spec[len(_prefix(spec)):] if spec.startswith(_prefix(spec))
                                 else spec, label=f"predictor {spec!r}")
    return f"{_prefix(spec)}{ref.canonical}"


def load_checked(spec: str) -> ForwardModel:
    """The forward model of 'dfm-km@CHECKPOINT[#HASH]', loaded (config, weights, state dict checked) through
    the same per-process cache the predictor uses, so a check before the first episode is not a second
    load in that process.  `CheckpointError` (one line naming the file) for anything unusable."""
    canonical(spec)  # exists, a dfm-km model, a given hash matches
    path = resolve(spec)
    model = _load(str(path), path.stat().st_mtime_ns)
    if model.config.variant != "dfm-km":
        raise checkpoints.CheckpointError(f"predictor {spec!r}: {path.name} is a {model.config.variant} "
                                          f"model; the predictor needs a dfm-km one")
    return model


def learned_predictor(spec: str, static_map=None) -> LearnedDfmKmPredictor:
    """A predictor for 'dfm-km@CHECKPOINT[#HASH]' (module docstring); the model is loaded once per
    process.  With a hash, the checkpoint must still hold those weights.  A 'dfm-km+map@' name needs
    the road's `static_map`."""
    path = resolve(spec)
    if _split(spec)[1]:
        canonical(spec)
    model = _load(str(path), path.stat().st_mtime_ns)
    label = spec if is_learned(spec) else PREFIX + spec
    if (spec.startswith(MAP_PREFIX) or model.config.uses_priors) and static_map is None:
        raise ValueError(f"{spec}: needs the road's static map")
    return LearnedDfmKmPredictor(model, label=label,
                                 static_map=static_map if spec.startswith(MAP_PREFIX) else None,
                                 prior_map=static_map if model.config.uses_priors else None)


class ZeroActionPredictor:
    """Environment frames of a learned forward model (a CFM-KM or a DFM-KM) for the zero-action reference
    trajectory (module docstring): timing both planners with the same forward model (scripts/table2.py)."""

    needs_oracle = False

    def __init__(self, fm: ForwardModel | str | os.PathLike) -> None:
        if not isinstance(fm, ForwardModel):
            self.path = resolve_fm(fm)
            fm = load_forward_model(self.path)
        if fm.config.variant not in ("cfm-km", "dfm-km"):
            raise ValueError(f"the zero-action predictor needs a cfm-km or dfm-km model, got "
                             f"{fm.config.variant}")
        self.fm = fm.eval()
        self.label = f"{fm.config.variant}-fm"

    @torch.inference_mode()  # no autograd bookkeeping at all (the frames are only read)
    def predict(self, obs: Observation, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
        states = torch.from_numpy(np.asarray(obs.states, dtype=np.float32))
        imgs = torch.from_numpy(np.ascontiguousarray(obs.rasters[:, :, :3])).to(torch.float32).div_(255.0)
        ref = kinematics.rollout(states[:, -1], torch.zeros(states.shape[0], horizon, 2))
        if self.fm.config.variant == "cfm-km":
            r = self.fm.unroll(imgs, states, km_states=ref)
        else:
            r = self.fm.unroll(imgs, horizon=horizon)
        return ref, r.images


PREDICTORS = ("constant-velocity", "oracle", "dfm-km@CHECKPOINT", "dfm-km+map@CHECKPOINT")
"""Environment predictors of `make_dfm_km_mpc`; CHECKPOINT: a forward-model checkpoint path or the name of a
shipped one (`resolve`)."""


def make_predictor(spec: str, static_map: StaticMap) -> EnvironmentPredictor:
    """The environment predictor named `spec` (one of PREDICTORS) for the road `static_map`."""
    predictors = {"constant-velocity": ConstantVelocityPredictor, "oracle": OraclePredictor}
    if is_learned(spec):
        # The learned DFM-KM forward model: dfm-km@PATH or dfm-km@SHIPPED_NAME.
        return learned_predictor(spec, static_map)
    if spec not in predictors:
        raise ValueError(f"unknown predictor {spec!r}; available: {', '.join(predictors)}, "
                         f"dfm-km@CHECKPOINT, dfm-km+map@CHECKPOINT")
    return predictors[spec](static_map)
