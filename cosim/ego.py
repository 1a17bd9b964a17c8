"""The ego vehicle: a car chosen from the log, driven in SUMO through the kinematic model.

For its first `CONTEXT` frames it follows its log (the context the controllers condition on); then each
step a controller's action advances its kinematic state (ppuu.kinematics.step, rear-centre reference) and
the result is placed in SUMO with `moveToXY` (keepRoute 2, or 6 on HOV nets) and `setPreviousSpeed`, so
SUMO-driven traffic sees it at its true position and speed and reacts to it.
"""

from __future__ import annotations

import numpy as np
import torch

from cosim.ngsim import FRAME_DT, MIN_DISPLACEMENT
from cosim.sumo import SumoSession, sumo_angle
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


class EgoVehicle:
    """The ego in SUMO: size, kinematic state, placement."""

    def __init__(self, session: SumoSession, length: float, width: float, *, keep_route: int = 2) -> None:
        self.session = session
        self.length = float(length)
        self.width = float(width)
        self.keep_route = keep_route
        self.state = np.zeros(5)
        self._added = False

    @property
    def heading(self) -> np.ndarray:
        return self.state[2:4]

    @property
    def front(self) -> np.ndarray:
        return self.state[:2] + self.length * self.state[2:4]

    @property
    def centre(self) -> np.ndarray:
        return self.state[:2] + 0.5 * self.length * self.state[2:4]

    def apply(self, action: np.ndarray) -> None:
        """Advance the kinematic state by one action (a0 [m/s^2], a1 [rad/s])."""
        self.state = kinematics.step(self.state, np.asarray(action, dtype=np.float64))

    def place(self) -> None:
        """Put the ego where its state says (before the simulation step)."""
        veh = self.session.sim.vehicle
        if not self._added:
            veh.add(EGO_ID, "main", typeID="ego", depart="now", departSpeed="0")
            veh.setLength(EGO_ID, self.length)
            veh.setWidth(EGO_ID, self.width)
            veh.setSpeedMode(EGO_ID, 0)
            veh.setLaneChangeMode(EGO_ID, 0)
            self._added = True
        x, y = self.front
        veh.moveToXY(EGO_ID, "", -1, float(x), float(y), angle=sumo_angle(self.state[2:4]),
                     keepRoute=self.keep_route)
        veh.setPreviousSpeed(EGO_ID, max(float(self.state[4]), 0.0))
