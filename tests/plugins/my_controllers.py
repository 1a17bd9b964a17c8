"""A user's own controller, outside the catalog: the worked example of docs/design-notes.md ("Your own
controller").  Run it by its path, with this directory on PYTHONPATH:

    PYTHONPATH=tests/plugins i80-cosim run --controller my_controllers:CruiseController,speed=12
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ppuu.bounds import bounded
from ppuu.control.base import Requirements
from ppuu.control.baselines import clip_actions, lane_keeping_turn
from ppuu.observation import Observation


@dataclass(frozen=True)
class CruiseConfig:
    """Its options (`--options speed=12`, or `,speed=12` after the name): fields with their ranges."""

    speed: float = bounded(15.0, 0.0, 40.0)
    """Target speed [m/s]."""
    gain: float = bounded(0.5, 0.0, 5.0)
    """Speed error -> acceleration [1/s]."""


class CruiseController:
    """Holds a target speed (a0 = gain * (speed - v)) and steers along its lane."""

    name = "cruise"
    requirements = Requirements()  # nothing beyond rasters and states

    def __init__(self, cruise: CruiseConfig = CruiseConfig()) -> None:
        self.cruise = cruise

    def reset(self, ids: Sequence = ()) -> None:
        pass  # stateless

    def act(self, obs: Observation) -> np.ndarray:
        a0 = self.cruise.gain * (self.cruise.speed - obs.state[:, 4])
        return clip_actions(np.stack([a0, lane_keeping_turn(obs)], axis=1))
