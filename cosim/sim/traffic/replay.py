"""Replay: vehicles follow their (smoothed) logged positions through `moveToXY`.

Each vehicle enters at its first logged frame and position, is moved to its logged front-bumper position
and heading every step (keepRoute 2, or 6 on nets with an HOV restriction, so the exact x, y is kept), with
`setPreviousSpeed` so that SUMO drivers behind it see its true speed, and is removed after its last frame.
Speed mode and lane-change mode 0: SUMO does not steer it.
"""

from __future__ import annotations

import numpy as np

from cosim.sim.sumo import SumoSession, VehicleStates
from cosim.sim.traffic.base import VCLASS_TYPES, install_routes_and_types, route_for
from cosim.sim.traffic.log import LogIndex


def sumo_id(vehicle_id: int) -> str:
    return str(int(vehicle_id))


class ReplayProvider:
    """Owns the logged vehicles in `vehicle_ids` and replays them."""

    name = "replay"

    def __init__(self, session: SumoSession, log: LogIndex, vehicle_ids, *, keep_route: int = 2) -> None:
        self.session = session
        self.log = log
        self.vehicle_ids = np.unique(np.asarray(list(vehicle_ids), dtype=np.int64))
        self.keep_route = keep_route
        self._rows = log.view(self.vehicle_ids)
        self.active: set[int] = set()
        self._seen: set[int] = set()
        self._current = None
        self._sids: tuple[str, ...] = ()
        install_routes_and_types(session)

    @classmethod
    def for_episode(cls, session: SumoSession, log: LogIndex, vehicle_ids, keep_route: int) -> ReplayProvider:
        return cls(session, log, vehicle_ids, keep_route=keep_route)

    def place(self, frame: int) -> None:
        veh = self.session.sim.vehicle
        rows = self._rows.at(frame)
        ids = rows.vehicle_id.tolist()
        present = set(ids)
        active = self.active
        for vid in active - present:  # log ended (or a gap): the vehicle leaves
            veh.remove(sumo_id(vid))
        calls = self.session.calls
        move, set_speed, keep = calls.move_to_xy, calls.set_previous_speed, self.keep_route
        sids = rows.sumo_id.tolist()
        # Per vehicle only what every step needs (this loop is most of the replay step beyond SUMO's own
        # calls); a new vehicle's route, type and size are looked up where it enters.
        for i, (vid, sid, (x, y), angle, speed) in enumerate(zip(
            ids, sids, rows.front.tolist(), rows.angle.tolist(), rows.speed.tolist(), strict=True,
        )):
            if vid not in active:
                self._seen.add(vid)
                track = self.log.track(vid)
                vtype = VCLASS_TYPES.get(int(track.v_class), "car")
                veh.add(sid, route_for(x, int(track.lane[0])), typeID=vtype, depart="now", departSpeed="0")
                veh.setLength(sid, float(rows.length[i]))
                veh.setWidth(sid, float(rows.width[i]))
                veh.setSpeedMode(sid, 0)
                veh.setLaneChangeMode(sid, 0)
            move(sid, "", -1, x, y, angle, keep)
            set_speed(sid, speed)
        self.active = present
        self._current = rows
        self._sids = tuple(sids)

    @property
    def entered(self) -> int:
        """Vehicles this provider has driven so far."""
        return len(self._seen)

    def observe(self) -> VehicleStates:
        """The states we placed: identical to SUMO's after the step (replay fidelity is tested)."""
        rows = self._current
        if rows is None or len(rows.vehicle_id) == 0:
            return VehicleStates.empty()
        n = len(rows.vehicle_id)
        return VehicleStates(
            self._sids, rows.front, rows.heading, rows.speed,
            np.zeros(n), rows.length, rows.width, ("",) * n,
        )

    def close(self) -> None:
        self.active = set()
        self._current = None
