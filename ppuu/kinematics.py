"""The kinematic bicycle model of the paper (eq. 1-4), batched and differentiable.

State  s = (x, y, u_x, u_y, v): rear-centre position [m] in the world frame, unit heading, speed [m/s].
Action a = (a0, a1): a0 acceleration [m/s^2], a1 turning strength [rad/s].

One step of length dt [s] (DESIGN.md §4; positive a1 turns left in the y-left world frame):

    x' = x + v u_x dt
    y' = y + v u_y dt
    v' = v + a0 dt
    u' = unit(u + a1 dt (-u_y, u_x))

Adding the orthogonal vector and normalising is a rotation of u by atan(a1 dt), so a whole horizon has
a closed form: headings and speeds are cumulative sums (`rollout`), which is what makes a 27-iteration
planner cheap.  `step` and `rollout` agree to float precision (tested).

`inverse` recovers the actions that map consecutive states onto each other exactly; `states_from_positions`
builds consistent states from a logged track of rear-centre positions, so that
forward(inverse(log)) == log.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ppuu.units import DT  # noqa: F401  (re-exported: the model's step is ppuu.units.DT)

ACCEL_BOUND = 6.17
"""|a0| bound [m/s^2] used to clip actions inferred from data (PPUU's 40 px/s^2)."""

TURN_BOUND = 1.0
"""|a1| bound [rad/s]: above any heading rate a car on I-80 reaches (lane changes stay below 0.2)."""

ACTION_LOW = (-9.0, -TURN_BOUND)
"""Lower action bounds (a0 [m/s^2], a1 [rad/s]) for controllers and the gymnasium action space: 9 m/s^2
is a passenger car's emergency braking (SUMO's emergencyDecel)."""
ACTION_HIGH = (4.5, TURN_BOUND)
"""Upper action bounds: 4.5 m/s^2 is above any passenger car's acceleration at highway speed."""

_EPS = 1e-8


def step(state, action, dt: float = DT):
    """One Euler step.  state (..., 5), action (..., 2) -> next state (..., 5).

    Takes torch tensors (differentiable) or NumPy arrays (the co-simulation's single ego, where a
    dozen tiny torch ops would cost more than the arithmetic); both run the same expressions.
    """
    xp = np if isinstance(state, np.ndarray) else torch
    x, y, ux, uy, v = (state[..., k] for k in range(5))
    a0, a1 = action[..., 0], action[..., 1]
    x_next = x + v * ux * dt
    y_next = y + v * uy * dt
    v_next = v + a0 * dt
    ux_raw = ux - a1 * dt * uy
    uy_raw = uy + a1 * dt * ux
    norm = xp.maximum(xp.sqrt(ux_raw * ux_raw + uy_raw * uy_raw), xp.asarray(_EPS, dtype=ux_raw.dtype))
    return xp.stack([x_next, y_next, ux_raw / norm, uy_raw / norm, v_next], -1)


def rollout(state: torch.Tensor, actions: torch.Tensor, dt: float = DT) -> torch.Tensor:
    """States after each action of a sequence, in closed form.

    state (..., 5), actions (..., T, 2) -> states (..., T, 5): entry t is the state after actions[..., t].
    """
    x0, y0, ux0, uy0, v0 = state.unbind(-1)
    a0, a1 = actions.unbind(-1)
    theta0 = torch.atan2(uy0, ux0).unsqueeze(-1)
    # Heading and speed *before* each step k (k = 0..T-1), then after each step.
    dtheta = torch.atan(a1 * dt)
    theta_after = theta0 + torch.cumsum(dtheta, dim=-1)
    v_after = v0.unsqueeze(-1) + torch.cumsum(a0 * dt, dim=-1)
    theta_before = torch.cat([theta0, theta_after[..., :-1]], dim=-1)
    v_before = torch.cat([v0.unsqueeze(-1), v_after[..., :-1]], dim=-1)
    # Positions use the heading and speed before the step (explicit Euler).  The heading vectors are
    # rotated from (ux0, uy0) by the accumulated angle so that a zero action keeps u bit-for-bit.
    rot_before = theta_before - theta0
    c, s = torch.cos(rot_before), torch.sin(rot_before)
    ux_b = ux0.unsqueeze(-1) * c - uy0.unsqueeze(-1) * s
    uy_b = ux0.unsqueeze(-1) * s + uy0.unsqueeze(-1) * c
    x = x0.unsqueeze(-1) + torch.cumsum(v_before * ux_b * dt, dim=-1)
    y = y0.unsqueeze(-1) + torch.cumsum(v_before * uy_b * dt, dim=-1)
    rot_after = theta_after - theta0
    c, s = torch.cos(rot_after), torch.sin(rot_after)
    ux_a = ux0.unsqueeze(-1) * c - uy0.unsqueeze(-1) * s
    uy_a = ux0.unsqueeze(-1) * s + uy0.unsqueeze(-1) * c
    return torch.stack([x, y, ux_a, uy_a, v_after], dim=-1)


def reference_trajectory(state: torch.Tensor, horizon: int) -> torch.Tensor:
    """(n, T, 5) zero-action rollout of (n, 5) states: keep speed and heading.  The poses the planners'
    predicted frames are centred on (ppuu.control.predictors) and the learning data's target frames
    (target_frames="reference")."""
    zeros = torch.zeros(state.shape[0], horizon, 2, dtype=state.dtype)
    return rollout(state, zeros)


def rollout_stepwise(state: torch.Tensor, actions: torch.Tensor, dt: float = DT) -> torch.Tensor:
    """Reference implementation of `rollout` by repeated `step` (used in tests)."""
    out = []
    for t in range(actions.shape[-2]):
        state = step(state, actions[..., t, :], dt)
        out.append(state)
    return torch.stack(out, dim=-2)


def inverse(states: torch.Tensor, dt: float = DT) -> torch.Tensor:
    """Actions that map states[..., t, :] onto states[..., t+1, :].

    states (..., T, 5) -> actions (..., T-1, 2).  Exact for headings: a1 = tan(dtheta) / dt.
    Positions are not used; they follow from headings and speeds (see `states_from_positions`).
    """
    v = states[..., 4]
    a0 = (v[..., 1:] - v[..., :-1]) / dt
    u0 = states[..., :-1, 2:4]
    u1 = states[..., 1:, 2:4]
    cross = u0[..., 0] * u1[..., 1] - u0[..., 1] * u1[..., 0]
    dot = (u0 * u1).sum(-1)
    a1 = torch.tan(torch.atan2(cross, dot)) / dt
    return torch.stack([a0, a1], dim=-1)


def states_from_positions(
    positions: torch.Tensor, dt: float = DT, min_speed: float = 1e-3, max_turn: float | None = None,
    headings: torch.Tensor | None = None,
) -> torch.Tensor:
    """Kinematic states consistent with a track of rear-centre positions.

    positions (..., T, 2) [m] -> states (..., T-1, 5).  Where the car moves faster than `min_speed`
    [m/s], state t has the heading of the displacement p[t+1]-p[t] and speed |p[t+1]-p[t]|/dt, so its
    step lands on p[t+1] exactly.  Slower, a displacement's direction is noise (a creeping car that
    slides sideways by centimetres): the previous heading is kept (or the next one, at the start; +x for
    a track that never moves) and the speed is the displacement's component along it.  With `max_turn`
    [rad/s], the heading turns by at most atan(max_turn dt) per step (the action bound of a1).  Given
    `headings` (..., T, 2) (e.g. a log's own, from its front bumper), those are used instead of the
    displacements' and speeds are the displacements' components along them.

    The bicycle model cannot move sideways, so the state positions are the integrated ones:
    states[t+1] = step(states[t], inverse action) holds exactly, and they depart from the log only by the
    residues of the slow or clipped steps.  Without slow or clipped steps they are the logged positions.
    """
    disp = positions[..., 1:, :] - positions[..., :-1, :]
    dist = torch.linalg.vector_norm(disp, dim=-1)
    moving = dist / dt > min_speed
    if headings is None:
        heading = _fill_headings(disp / dist.clamp_min(_EPS).unsqueeze(-1), moving)
    else:
        heading = headings[..., :-1, :] / torch.linalg.vector_norm(headings[..., :-1, :], dim=-1,
                                                                   keepdim=True).clamp_min(_EPS)
    if max_turn is not None:
        heading = _limit_turns(heading, math.atan(max_turn * dt))
    along = (disp * heading).sum(-1).clamp_min(0.0)
    exact = moving & ((disp - heading * dist.unsqueeze(-1)).abs().amax(-1) < 1e-9)
    speed = torch.where(exact, dist, along) / dt
    step_disp = heading * (speed * dt).unsqueeze(-1)
    start = positions[..., :1, :]
    pos = torch.cat([start, start + torch.cumsum(step_disp[..., :-1, :], dim=-2)], dim=-2)
    return torch.cat([pos, heading, speed.unsqueeze(-1)], dim=-1)


def _limit_turns(heading: torch.Tensor, max_step: float) -> torch.Tensor:
    """Headings (..., T, 2) whose angle changes by at most max_step [rad] per step (sequential).

    The recurrence out[t] = out[t-1] + clamp(wrap(theta[t] - out[t-1])) cannot be vectorised over time.
    For a few tracks (a logged vehicle: T up to thousands of frames) it runs on Python floats, ~50x
    faster than one torch op per frame and bit-identical to it (float64 `%` is torch.remainder's
    fmod-then-sign rule; clamp and add are exact IEEE operations); for many rows it steps all rows at
    once with tensor ops."""
    theta = torch.atan2(heading[..., 1], heading[..., 0])
    rows = theta.reshape(-1, theta.shape[-1]) if theta.dim() else theta.reshape(1, 1)
    if theta.dtype == torch.float64 and rows.shape[0] <= _SCALAR_ROWS:
        two_pi, lo, hi = 2 * math.pi, -max_step, max_step
        out_rows = []
        for row in rows.tolist():
            prev = row[0]
            done = [prev]
            for value in row[1:]:
                d = (value - prev + math.pi) % two_pi - math.pi
                prev = prev + (lo if d < lo else hi if d > hi else d)
                done.append(prev)
            out_rows.append(done)
        out = torch.tensor(out_rows, dtype=theta.dtype).reshape(theta.shape)
    else:
        out = theta.clone()
        for t in range(1, theta.shape[-1]):
            d = torch.remainder(theta[..., t] - out[..., t - 1] + math.pi, 2 * math.pi) - math.pi
            out[..., t] = out[..., t - 1] + d.clamp(-max_step, max_step)
    return torch.stack([torch.cos(out), torch.sin(out)], dim=-1)


_SCALAR_ROWS = 64
"""Up to this many rows `_limit_turns` loops on Python floats (~0.3 us a frame) rather than stepping all
rows with torch ops (~30 us a frame)."""


def _fill_headings(heading: torch.Tensor, moving: torch.Tensor) -> torch.Tensor:
    """Carry the last valid heading forward over standstills (then backward for a leading standstill)."""
    flat_h = heading.reshape(-1, heading.shape[-2], 2).clone()
    flat_m = moving.reshape(-1, moving.shape[-1])
    for b in range(flat_h.shape[0]):
        idx = torch.nonzero(flat_m[b]).flatten()
        if idx.numel() == 0:
            flat_h[b] = torch.tensor([1.0, 0.0], dtype=heading.dtype)
            continue
        # Index of the most recent moving step at or before t (the first moving step for earlier t).
        t = torch.arange(flat_m.shape[1])
        last = torch.searchsorted(idx, t, right=True) - 1
        src = idx[last.clamp_min(0)]
        flat_h[b] = flat_h[b, src]
    return flat_h.reshape(heading.shape)
