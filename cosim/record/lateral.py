"""`LateralSpeedLimiter`: keeps each SUMO vehicle's lateral speed proportional to its forward speed
(`VehicleMix.lat_speed_factor`).  Used by the recorder and by the SUMO-driven traffic provider
(`cosim.traffic.sumo_driven`).
"""

from __future__ import annotations

import numpy as np

from cosim.record.demand import VehicleMix


class LateralSpeedLimiter:
    """Keeps every vehicle's maxSpeedLat a function of its speed (see VehicleMix.lat_speed_factor).

    Values are quantised to 0.02 m/s and only sent to SUMO when they change, so a step costs a few
    calls, not one per vehicle.
    """

    QUANTUM = 0.02  # [m/s]

    def __init__(self, mix: VehicleMix) -> None:
        self.mix = mix
        self.standing = mix.lat_speed_standing
        self.below = mix.lat_speed_standing_below
        self.hi = mix.lat_speed_max
        self.current: dict[str, int] = {}
        self.factor: dict[str, float] = {}

    def update(self, veh, ids, speed: np.ndarray, arrived) -> None:
        for vid in arrived:
            self.current.pop(vid, None)
            self.factor.pop(vid, None)
        if len(ids) == 0:
            return
        for vid in ids:
            if vid not in self.factor:
                self.factor[vid] = min(self.mix.lat_speed_factor,
                                       self.mix.lat_rear_sweep / veh.getLength(vid))
        factor = np.array([self.factor[vid] for vid in ids])
        fade = self.standing * np.clip(1.0 - speed / self.below, 0.0, 1.0)
        want = np.clip(np.maximum(factor * speed, fade), self.QUANTUM, self.hi)
        bins = np.rint(want / self.QUANTUM).astype(np.int64)
        for vid, b in zip(ids, bins.tolist(), strict=True):
            if self.current.get(vid) != b:
                veh.setMaxSpeedLat(vid, min(self.hi, b * self.QUANTUM))
                self.current[vid] = b
