"""SUMO-driven traffic: vehicles enter as the log has them, then SUMO's own models drive them.

A vehicle is inserted at its first logged frame, position and speed (one `moveToXY` with keepRoute 1, which
puts it on its lane of the route), and from the next step on SUMO's car-following and lane-change models
(Krauss and LC2013 by default; `SumoConfig.car_follow_model` and the sublane model are session
options) drive it to the end of the network, where it arrives and leaves.  It sees the ego and reacts to it.
"""

from __future__ import annotations

import bisect

import numpy as np

from cosim.sim.drivers import LateralSpeedLimiter, VehicleMix
from cosim.sim.sumo import SumoSession, VehicleStates
from cosim.sim.traffic.base import VCLASS_TYPES, install_routes_and_types, route_for
from cosim.sim.traffic.log import LogIndex
from cosim.sim.traffic.replay import sumo_id

DEFAULT_SPEED_MODE = 31
DEFAULT_LANE_CHANGE_MODE = 1621


class SumoProvider:
    """Owns the logged vehicles in `vehicle_ids`; inserts them from the log, then SUMO drives."""

    name = "sumo"

    def __init__(self, session: SumoSession, log: LogIndex, vehicle_ids) -> None:
        self.session = session
        self.log = log
        self.vehicle_ids = np.unique(np.asarray(list(vehicle_ids), dtype=np.int64))
        self._rows = log.view(self.vehicle_ids)
        # The entered vehicles as (vehicle id, SUMO id), sorted by vehicle id: the order of `driving`;
        # and the same as a flag per vehicle id, for the per-frame test.
        self._order: list[tuple[int, str]] = []
        self._entered_flag = np.zeros(int(self.vehicle_ids.max()) + 1 if len(self.vehicle_ids) else 0, bool)
        # (length, width) [m] each vehicle was given at insertion, which SUMO reports back unchanged.
        self._sizes: dict[str, tuple[float, float]] = {}
        self._pending_release: list[tuple[str, float]] = []
        self.driving: list[str] = []
        # LC2013 slides slow cars sideways at up to 1.2 m/s (a crab walk the recorder measured); the same
        # speed-dependent cap on lateral speed as in the recordings keeps lane changes car-like.
        self._lateral = LateralSpeedLimiter(VehicleMix())
        install_routes_and_types(session)

    @classmethod
    def for_episode(cls, session: SumoSession, log: LogIndex, vehicle_ids, keep_route: int) -> SumoProvider:
        # keep_route is how vehicles placed at their logged x, y every step keep it; SUMO's drivers are
        # placed once, at insertion (keepRoute 1, so SUMO picks the lane), and then drive themselves.
        return cls(session, log, vehicle_ids)

    def place(self, frame: int) -> None:
        veh = self.session.sim.vehicle
        alive = self._alive if self._pending_release else set()
        for sid, speed in self._pending_release:  # inserted last step: hand over to SUMO's models
            if sid in alive:
                # A speed set before insertion is lost; set it now that the vehicle is on the road.
                veh.setPreviousSpeed(sid, speed)
                veh.setSpeedMode(sid, DEFAULT_SPEED_MODE)
                veh.setLaneChangeMode(sid, DEFAULT_LANE_CHANGE_MODE)
                veh.setSpeed(sid, -1)
        self._pending_release = []
        rows = self._rows.at(frame)
        new = rows.first | ~self._entered_flag[rows.vehicle_id]
        for i in np.flatnonzero(new):
            vid = int(rows.vehicle_id[i])
            if self._entered_flag[vid]:
                continue
            self._entered_flag[vid] = True
            track = self.log.track(vid)
            sid = sumo_id(vid)
            x, y = rows.front[i]
            veh.add(sid, route_for(x, int(track.lane[0])), typeID=VCLASS_TYPES.get(int(track.v_class), "car"),
                    depart="now", departSpeed="0")
            size = (float(rows.length[i]), float(rows.width[i]))
            veh.setLength(sid, size[0])
            veh.setWidth(sid, size[1])
            self._sizes[sid] = size
            bisect.insort(self._order, (vid, sid))
            veh.setSpeedMode(sid, 0)
            veh.setLaneChangeMode(sid, 0)
            veh.moveToXY(sid, "", -1, float(x), float(y), angle=float(rows.angle[i]), keepRoute=1)
            self._pending_release.append((sid, float(rows.speed[i])))

    @property
    def entered(self) -> int:
        """Vehicles this provider has driven so far."""
        return len(self._order)

    @property
    def _alive(self) -> set[str]:
        return set(self.session.sim.vehicle.getIDList())

    def observe(self) -> VehicleStates:
        alive = self._alive
        before = self.driving
        self.driving = [sid for _, sid in self._order if sid in alive]
        states = self.session.read_state(self.driving, self._sizes)
        gone = set(before) - set(self.driving)
        self._lateral.update(self.session.sim.vehicle, list(states.ids), states.speed, gone)
        return states

    def close(self) -> None:
        self._order = []
        self._entered_flag[:] = False
        self._sizes = {}
        self.driving = []
