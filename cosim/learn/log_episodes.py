"""A slot's log as per-vehicle learning episodes (what `cosim.learn.dataset_build` stores, and what
`cosim.learn.egos` recomputes the split from).

For every vehicle of a slot's log (`cosim.runtime.world.World.log`: 15-frame smoothing; gaps of up to
1 s interpolated, the pieces around a longer gap vehicles of their own):

* states: the ones the co-simulation gives a logged ego (`cosim.sim.ego.log_states(track.rear,
  track.heading)`: integrated rear-centre positions, the log's headings with the turn limit);
* actions by the exact inverse of the kinematic model (`ppuu.kinematics.inverse`).  A speed step beyond
  |a0| <= ACCEL_BOUND is clipped and the speed tracks the log's from there (v_{t+1} = v_t +
  clip(v*_{t+1} - v_t)), positions re-integrated, so states[t + 1] == step(states[t], actions[t]) holds for
  every stored frame; turns beyond TURN_BOUND are limited by log_states itself.  Both are counted;
* valid frames: the ego's raster window inside the logged study area, i.e. its centre x in
  [36.1, 466.9] m (PPUU's `valid`); the episode is the longest contiguous run of them, skipped (and
  counted) when shorter than `min_frames`;
* the distance of the states from the log's rear centres (`state_drift`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from cosim.sim.ego import log_states
from cosim.sim.network import STUDY_AREA_X
from ppuu import kinematics
from ppuu.raster_spec import DEFAULT_SPEC

VALID_X = (STUDY_AREA_X[0] + DEFAULT_SPEC.length / 2, STUDY_AREA_X[1] - DEFAULT_SPEC.length / 2)
"""Range of an ego's centre x [m] where its raster window lies inside the logged study area."""


@dataclass
class _Episode:
    slot: int
    vehicle_id: int
    first_frame: int
    states: np.ndarray  # (n, 5) float64
    actions: np.ndarray  # (n, 2) float64, last row NaN
    length: float
    width: float
    drift: np.ndarray  # (n,) float32 [m]


def track_speeds(v_target: np.ndarray, bound: float = kinematics.ACCEL_BOUND,
                 dt: float = kinematics.DT) -> tuple[np.ndarray, np.ndarray]:
    """Speeds (T,) that follow v_target (T,) with steps of at most bound * dt, and the clipped steps
    (T-1,) bool.  Unchanged where no step exceeds the bound."""
    dv = bound * dt
    steps = np.diff(v_target)
    clipped = np.abs(steps) > dv
    if not clipped.any():
        return v_target, clipped
    v = v_target.copy()
    clipped[:] = False
    for t in range(len(v) - 1):
        d = v_target[t + 1] - v[t]
        if abs(d) > dv:
            d = math.copysign(dv, d)
            clipped[t] = True
        v[t + 1] = v[t] + d
    return v, clipped


def clip_states(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States (T, 5) whose speed steps respect ACCEL_BOUND (positions re-integrated as
    `kinematics.states_from_positions` integrates them), and the clipped steps (T-1,) bool."""
    v, clipped = track_speeds(states[:, 4])
    if not clipped.any():
        return states, clipped
    out = states.copy()
    out[:, 4] = v
    disp = out[:-1, 2:4] * (v[:-1] * kinematics.DT)[:, None]
    out[1:, :2] = states[0, :2] + np.cumsum(disp, axis=0)
    return out, clipped


def _turn_rates(heading: np.ndarray) -> np.ndarray:
    """|a1| (T-1,) [rad/s] of a sequence of unit headings (T, 2), before any turn limit."""
    u0, u1 = heading[:-1], heading[1:]
    cross = u0[:, 0] * u1[:, 1] - u0[:, 1] * u1[:, 0]
    dot = (u0 * u1).sum(-1)
    return np.abs(np.tan(np.arctan2(cross, dot))) / kinematics.DT


def state_drift(states: np.ndarray, rear: np.ndarray) -> np.ndarray:
    """(n,) float32 distance [m] of the states' rear centres (n, 5) from the log's (n, 2).

    `log_states` integrates positions through the bicycle model, which cannot move sideways: where the
    log's car creeps sideways (a lane change at walking pace in a jam, when its front moves less than
    5 cm per frame and its heading is held), the kinematic car does not follow, and over a long jam it
    drifts by metres (up to 4.6 m in our 0515-0530 recording), into the neighbouring lane's cars."""
    return np.hypot(states[:, 0] - rear[:, 0], states[:, 1] - rear[:, 1]).astype(np.float32)


def longest_run(valid: np.ndarray) -> tuple[int, int]:
    """(lo, hi) of the longest run of True in valid (T,) (the first on ties; (0, 0) if none)."""
    if not valid.any():
        return 0, 0
    padded = np.r_[False, valid, False].astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    starts, ends = edges[0::2], edges[1::2]
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


def slot_episodes(log, slot_index: int, min_frames: int, counts: dict,
                  max_vehicles: int | None = None) -> list[_Episode]:
    """The episodes of one slot's log (counts updated in place)."""
    episodes = []
    for vid in sorted(log.tracks)[:max_vehicles]:
        track = log.tracks[vid]
        counts["vehicles"] += 1
        if len(track) < 3:
            counts["skipped_no_valid_frames"] += 1
            continue
        states, clipped = clip_states(log_states(track.rear, track.heading))  # (T-1, 5)
        centre_x = states[:, 0] + 0.5 * track.length * states[:, 2]
        lo, hi = longest_run((centre_x >= VALID_X[0]) & (centre_x <= VALID_X[1]))
        n = hi - lo
        if n == 0:
            counts["skipped_no_valid_frames"] += 1
            continue
        if n < min_frames:
            counts["skipped_short"] += 1
            continue
        st = states[lo:hi]
        actions = np.full((n, 2), np.nan)
        actions[:-1] = kinematics.inverse(torch.from_numpy(st)).numpy()
        counts["actions"] += n - 1
        counts["clipped_a0"] += int(clipped[lo:hi - 1].sum())
        counts["clipped_a1"] += int((_turn_rates(track.heading[lo:hi]) > kinematics.TURN_BOUND).sum())
        episodes.append(_Episode(slot_index, int(vid), int(track.frames[lo]), st, actions,
                                 float(track.length), float(track.width), state_drift(st, track.rear[lo:hi])))
    return episodes
