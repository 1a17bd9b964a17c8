"""What a controller sees: the batched observation of DESIGN.md §5.

One `Observation` holds n agents (the ego, or many learned-traffic vehicles).  Rasters and states are the
last `CONTEXT` frames, oldest first.  The co-simulation hands out views of its ring buffers: the arrays
are valid until the next step, so a controller that keeps an observation copies it.
The neighbour arrays describe the other vehicles around each agent at
the current frame in the world frame, for planners whose environment predictors extrapolate them; the
oracle future is the log's, present only where the traffic replays the log.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CONTEXT = 20
"""Context frames (2 s at 10 Hz)."""

REAR, CENTRE, FRONT = 0.0, 0.5, 1.0
"""Reference points of a vehicle as fractions of its length from the rear bumper: the kinematic state's
rear centre, the geometric centre (rasters, boxes, neighbours) and the front bumper (NGSIM, SUMO)."""


def shift(points, heading, length, from_ref: float, to_ref: float):
    """The one conversion between reference points: points (..., 2) [m] at reference `from_ref` of
    vehicles with unit headings (..., 2) and lengths (...) [m] -> the same vehicles' points at `to_ref`
    (REAR, CENTRE or FRONT).  NumPy arrays or torch tensors."""
    k = (to_ref - from_ref) * length
    return points + (k[..., None] if hasattr(k, "shape") and k.shape else k) * heading


@dataclass(frozen=True)
class Neighbours:
    """Other vehicles around each agent, padded to m per agent.  World frame, geometric centres."""

    centre: np.ndarray
    """(n, m, 2) [m]."""
    heading: np.ndarray
    """(n, m, 2) unit."""
    speed: np.ndarray
    """(n, m) [m/s]."""
    length: np.ndarray
    """(n, m) [m]."""
    width: np.ndarray
    """(n, m) [m]."""
    valid: np.ndarray
    """(n, m) bool: False for padding."""


@dataclass(frozen=True)
class Observation:
    """The batched input of `Controller.act`."""

    rasters: np.ndarray
    """(n, CONTEXT, 4, 117, 24) uint8: lanes, vehicles, off-road, ego footprint."""
    states: np.ndarray
    """(n, CONTEXT, 5) float32: rear-centre x, y [m], unit heading, speed [m/s]; last row = now."""
    length: np.ndarray
    """(n,) [m]."""
    width: np.ndarray
    """(n,) [m]."""
    lane_offset: np.ndarray
    """(n,) lateral offset [m, + left] of the rear-centre from its lane's centre line (0 off-road)."""
    lane_heading: np.ndarray
    """(n, 2) unit direction of that lane at the agent."""
    neighbours: Neighbours
    """The surrounding vehicles now."""
    expert_action: np.ndarray | None = None
    """(n, 2) the log's own next action (a0 [m/s^2], a1 [rad/s]) where the agent has a log."""
    oracle_future: Neighbours | None = None
    """The log's future of the neighbours: arrays (n, T, m, ...) for t+1..t+T (replay traffic only)."""
    ids: tuple = ()
    """(n,) the agents' ids (str), stable while an agent lives: per-agent controller state is keyed by
    them (`Controller.reset`).  () for an observation built by hand: then the agents are 0..n-1."""

    def agent_ids(self) -> tuple:
        """`ids`, or 0..n-1 where none were given."""
        return self.ids if self.ids else tuple(range(len(self)))

    def __len__(self) -> int:
        return len(self.states)

    @property
    def state(self) -> np.ndarray:
        """(n, 5) the current kinematic state."""
        return self.states[:, -1]
