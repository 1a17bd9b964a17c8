"""The ego vehicle: a car chosen from the log, driven in SUMO through the kinematic model.

The ego is agent 0 of the episode's controlled agents (`cosim.sim.traffic.controlled.AgentGroup`, SUMO id
`EGO_ID`): for its first `CONTEXT` frames it follows its log (the context the controllers condition on);
then each step a controller's action advances its kinematic state (ppuu.kinematics.step, rear-centre
reference) and the result is placed in SUMO with `moveToXY` (keepRoute 2, or 6 on HOV nets) and
`setPreviousSpeed`, so SUMO-driven traffic sees it at its true position and speed and reacts to it.
This module turns a logged track into the kinematic states and actions every agent follows.
"""

from __future__ import annotations

import numpy as np
import torch

from cosim.ngsim import FRAME_DT, MIN_DISPLACEMENT
from ppuu import kinematics

EGO_ID = "ego"


HEADING_MIN_SPEED = MIN_DISPLACEMENT / FRAME_DT
"""Below this speed [m/s] (0.05 m per frame, as `cosim.ngsim.to_tracks` uses) a logged displacement is
too small to give a heading: creeping cars in a jam slide sideways by centimetres, which would turn the
kinematic heading by tens of degrees.  The previous heading is kept instead (the bicycle model cannot
move sideways, so those centimetres are not reproduced)."""


def log_states(rear: np.ndarray, heading: np.ndarray | None = None) -> np.ndarray:
    """Kinematic states (T-1, 5) consistent with a logged rear-centre track (T, 2) [m] (float64).

    With the log's own headings (T, 2) (`VehicleTrack.heading`, from the front bumper's displacement,
    held over standstills), a rear point that swings when the heading changes does not become a
    sideways motion of the car."""
    rear = torch.from_numpy(np.asarray(rear, dtype=np.float64))
    h = None if heading is None else torch.from_numpy(np.asarray(heading, dtype=np.float64))
    return kinematics.states_from_positions(rear, min_speed=HEADING_MIN_SPEED, max_turn=kinematics.TURN_BOUND,
                                            headings=h).numpy()


def log_actions(states: np.ndarray) -> np.ndarray:
    """The log's own actions (T-1, 2) between consecutive kinematic states (T, 5)."""
    return kinematics.inverse(torch.from_numpy(states)).numpy()
