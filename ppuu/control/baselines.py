"""Baseline controllers that need no model (DESIGN.md §5; the interface: ppuu.control.base).

Actions are (a0 [m/s^2], a1 [rad/s]) as in ppuu.kinematics.

* `ExpertController`: the log's own actions (fidelity gate: in replay traffic it reproduces the log);
* `KeepLaneController`: constant speed, steering along its lane's centre line;
* `IdmController`: the Intelligent Driver Model on the leader in its lane, plus the same lane keeping.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ppuu.bounds import bounded
from ppuu.control.base import Requirements
from ppuu.kinematics import ACTION_HIGH, ACTION_LOW
from ppuu.observation import CENTRE, REAR, Observation, shift


def clip_actions(actions: np.ndarray) -> np.ndarray:
    return np.clip(actions, ACTION_LOW, ACTION_HIGH)


def _angle(v: np.ndarray) -> np.ndarray:
    return np.arctan2(v[..., 1], v[..., 0])


@dataclass(frozen=True)
class LaneKeepingConfig:
    """A critically damped lateral controller on the lane centre line."""

    omega: float = bounded(0.6, 0.0, 10.0)
    """Natural frequency of the lateral response [rad/s]."""
    min_speed: float = bounded(3.0, 0.0, 60.0, lo_open=True)
    """Speed floor [m/s] in the offset gain (the gain ~ 1/v explodes at standstill)."""


def lane_keeping_turn(obs: Observation, cfg: LaneKeepingConfig = LaneKeepingConfig()) -> np.ndarray:
    """a1 [rad/s] that steers each agent back to its lane centre: -2w e_heading - w^2 offset / v."""
    heading = obs.state[:, 2:4]
    err = _angle(heading) - _angle(obs.lane_heading)
    err = (err + np.pi) % (2 * np.pi) - np.pi
    v = np.maximum(obs.state[:, 4], cfg.min_speed)
    return -2.0 * cfg.omega * err - cfg.omega**2 * obs.lane_offset / v


class ExpertController:
    """Replays the log's actions (requires `obs.expert_action`)."""

    name = "expert"
    requirements = Requirements(needs_log=True)
    """It can drive an agent only while the agent's log lasts (traffic it drives leaves at the log's end)."""

    def reset(self, ids: Sequence = ()) -> None:
        pass  # stateless

    def act(self, obs: Observation) -> np.ndarray:
        if obs.expert_action is None:
            raise ValueError("the expert controller needs the log's actions (obs.expert_action is None)")
        return np.asarray(obs.expert_action, dtype=np.float64)


class KeepLaneController:
    """Constant speed, steering along the lane."""

    name = "keep-lane"
    requirements = Requirements()

    def __init__(self, lane: LaneKeepingConfig = LaneKeepingConfig()) -> None:
        self.lane = lane

    def reset(self, ids: Sequence = ()) -> None:
        pass  # stateless

    def act(self, obs: Observation) -> np.ndarray:
        a1 = lane_keeping_turn(obs, self.lane)
        return clip_actions(np.stack([np.zeros_like(a1), a1], axis=1))


@dataclass(frozen=True)
class IdmConfig:
    """Intelligent Driver Model parameters (Treiber et al.), highway values."""

    desired_speed: float = bounded(29.0, 0.0, 60.0, lo_open=True)
    """v0 [m/s] (65 mph is the I-80 limit); > 0 (the free-road term divides by it)."""
    time_headway: float = bounded(1.2, 0.0, 10.0)
    """T [s]."""
    min_gap: float = bounded(2.0, 0.0, 50.0)
    """s0 [m], bumper to bumper."""
    max_accel: float = bounded(1.5, 0.0, 10.0, lo_open=True)
    """a [m/s^2]."""
    comfort_decel: float = bounded(2.0, 0.0, 10.0, lo_open=True)
    """b [m/s^2]."""
    lane_band: float = bounded(1.6, 0.0, 10.0, lo_open=True)
    """A vehicle whose centre is within this lateral distance [m] of the agent's axis is in its lane."""
    lookahead: float = bounded(100.0, 0.0, 1000.0, lo_open=True)
    """Leaders farther than this [m] are ignored."""


def leaders(obs: Observation, cfg: IdmConfig) -> tuple[np.ndarray, np.ndarray]:
    """Bumper gap [m] (inf if none) and speed [m/s] of each agent's leader in its lane."""
    st = obs.state
    heading = st[:, 2:4]
    centre = shift(st[:, :2], heading, obs.length, REAR, CENTRE)
    nb = obs.neighbours
    if nb.centre.shape[1] == 0:
        return np.full(len(st), np.inf), np.zeros(len(st))
    d = nb.centre - centre[:, None, :]
    forward = np.einsum("nmk,nk->nm", d, heading)
    lateral = d[..., 1] * heading[:, None, 0] - d[..., 0] * heading[:, None, 1]
    gap = forward - 0.5 * (obs.length[:, None] + nb.length)
    ahead = nb.valid & (forward > 0) & (np.abs(lateral) < cfg.lane_band) & (gap < cfg.lookahead)
    gap = np.where(ahead, gap, np.inf)
    k = np.argmin(gap, axis=1)
    rows = np.arange(len(st))
    return gap[rows, k], np.where(np.isfinite(gap[rows, k]), nb.speed[rows, k], 0.0)


class IdmController:
    """IDM along the lane with lane keeping."""

    name = "idm"
    requirements = Requirements()

    def __init__(self, idm: IdmConfig = IdmConfig(), lane: LaneKeepingConfig = LaneKeepingConfig()) -> None:
        self.idm = idm
        self.lane = lane

    def reset(self, ids: Sequence = ()) -> None:
        pass  # stateless

    def act(self, obs: Observation) -> np.ndarray:
        c = self.idm
        v = obs.state[:, 4]
        gap, v_lead = leaders(obs, c)
        s_star = c.min_gap + np.maximum(
            0.0, v * c.time_headway + v * (v - v_lead) / (2 * np.sqrt(c.max_accel * c.comfort_decel))
        )
        interaction = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
        a0 = c.max_accel * (1 - (v / c.desired_speed) ** 4 - interaction)
        a1 = lane_keeping_turn(obs, self.lane)
        return clip_actions(np.stack([a0, a1], axis=1))
