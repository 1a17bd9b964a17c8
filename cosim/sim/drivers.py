"""SUMO's drivers as this project sets them, for recordings (`cosim.record`) and SUMO-driven traffic
(`cosim.sim.traffic.sumo_driven`) alike: the vehicle classes, sizes and headways (`VehicleMix`) and
`LateralSpeedLimiter`, which keeps each vehicle's lateral speed proportional to its forward speed
(`VehicleMix.lat_speed_factor`).  Both decide a recording's bytes, so the recording cache key hashes this
module (`cosim.record.cache`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleMix:
    """Vehicle classes, their shares and sizes (NGSIM I-80: about 94 % autos, 4 % trucks, 2 % motos)."""

    car_share: float = 0.94
    """Share of passenger cars (NGSIM v_Class 2)."""
    truck_share: float = 0.04
    """Share of trucks (v_Class 3)."""
    moto_share: float = 0.02
    """Share of motorcycles (v_Class 1)."""
    car_length: tuple[float, float, float, float] = (4.5, 0.45, 3.6, 5.8)
    """Car length [m]: (mean, standard deviation, min, max) of a clipped normal."""
    car_width: tuple[float, float, float, float] = (1.8, 0.08, 1.6, 2.05)
    """Car width [m]: (mean, standard deviation, min, max) of a clipped normal."""
    truck_length: tuple[float, float] = (10.0, 16.0)
    """Truck length [m]: (min, max) of a uniform distribution."""
    truck_width: float = 2.5
    """Truck width [m]."""
    moto_length: float = 2.2
    """Motorcycle length [m]."""
    moto_width: float = 0.8
    """Motorcycle width [m]."""
    car_tau: tuple[float, float, float, float] = (1.4, 0.2, 1.0, 1.9)
    """Car desired time headway [s] (Krauss tau): (mean, sd, min, max).  NGSIM I-80 jams carry about
    16 m per vehicle at 6 m/s, which SUMO's default tau of 1 s (12.5 m) undercuts."""
    truck_tau: float = 1.6
    """Truck desired time headway [s]."""
    moto_tau: float = 1.2
    """Motorcycle desired time headway [s]."""
    lat_speed_max: float = 3.7 / 3.0
    """Largest lateral speed of a lane change [m/s] (SUMO maxSpeedLat): a lane width in 3 s."""
    lat_speed_factor: float = 0.2
    """Largest lateral speed of a lane change per unit of forward speed.  The recorder keeps each
    vehicle's maxSpeedLat at max(f * v, standing * (1 - v / standing_below)), clipped to
    lat_speed_max, with f = min(lat_speed_factor, lat_rear_sweep / length), so a moving car's lane
    change heads at most atan(0.2) = 11 degrees off the lane and a 15 m truck's 3.4 degrees.
    Without it LC2013 moves a car that crawls in a jam sideways at 3.7 m / lanechange.duration, a
    crab walk no car can do (SUMO's lcMaxSpeedLatFactor does not bound LC2013's ordinary lane
    changes)."""
    lat_rear_sweep: float = 0.9
    """Bound [m] on length * tan(heading) of a lane change: how far the rear of a vehicle whose rear
    follows its front (rear = front - length * heading) swings out; long vehicles change lanes at
    flatter angles."""
    lat_speed_standing: float = 0.25
    """Lateral speed [m/s] of a lane change at standstill.  Not 0: a car stopped halfway through a
    lane change blocks two lanes until it finishes (0.02 m/s gridlocked the jam).  It fades out by
    `lat_speed_standing_below`; below that speed the front moves less than 0.05 m per frame, too
    little for a heading to be read from the positions."""
    lat_speed_standing_below: float = 0.5
    """Forward speed [m/s] at which the standstill lateral speed has faded out."""
    types_per_class: tuple[int, int, int] = (24, 6, 2)
    """Number of vTypes (sampled sizes) for cars, trucks, motorcycles; SUMO draws a type per vehicle."""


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
