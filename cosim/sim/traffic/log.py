"""The log as seen by the simulation: per-frame lookup of every tracked vehicle.

Built once from `cosim.ngsim.to_tracks` output; a frame's rows are one contiguous slice, so providers,
the oracle predictor and the episode find "who is where at frame f" without Python loops over vehicles.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cosim.sim.ego import log_actions, log_states
from cosim.sim.sumo import sumo_angle


@dataclass(frozen=True)
class FrameSlice:
    """Vehicles of the log at one frame; arrays share one order."""

    vehicle_id: np.ndarray
    """(n,) int64 NGSIM ids."""
    front: np.ndarray
    """(n, 2) front-bumper centre [m]."""
    heading: np.ndarray
    """(n, 2) unit heading."""
    speed: np.ndarray
    """(n,) [m/s]."""
    length: np.ndarray
    """(n,) [m]."""
    width: np.ndarray
    """(n,) [m]."""
    first: np.ndarray
    """(n,) bool: the vehicle's first logged frame."""
    angle: np.ndarray
    """(n,) SUMO angle of the heading [deg clockwise from north]."""
    sumo_id: np.ndarray
    """(n,) object: the vehicle's SUMO id (str of the NGSIM id)."""
    last: np.ndarray
    """(n,) bool: the vehicle's last logged frame."""


class LogIndex:
    """All tracks of a slot, sorted by frame for slicing."""

    def __init__(self, tracks: Sequence) -> None:
        if not tracks:
            raise ValueError("the log has no usable vehicle tracks")
        self.tracks = {int(t.vehicle_id): t for t in tracks}
        frames = np.concatenate([t.frames for t in tracks])
        vid = np.concatenate([np.full(len(t.frames), t.vehicle_id, dtype=np.int64) for t in tracks])
        front = np.concatenate([t.front for t in tracks])
        heading = np.concatenate([t.heading for t in tracks])
        speed = np.concatenate([t.speed for t in tracks])
        length = np.concatenate([np.full(len(t.frames), t.length) for t in tracks])
        width = np.concatenate([np.full(len(t.frames), t.width) for t in tracks])
        first = np.concatenate([np.arange(len(t.frames)) == 0 for t in tracks])
        last = np.concatenate([np.arange(len(t.frames)) == len(t.frames) - 1 for t in tracks])
        order = np.lexsort((vid, frames))
        self.frames = frames[order]
        heading = heading[order]
        # SUMO's angle per row, computed once here rather than per vehicle and step in the providers.
        angle = sumo_angle(heading)
        self._cols = dict(
            vehicle_id=vid[order], front=front[order], heading=heading, speed=speed[order],
            length=length[order], width=width[order], first=first[order], angle=angle,
            sumo_id=np.array([str(v) for v in vid[order]], dtype=object), last=last[order],
        )
        self.first_frame = int(self.frames[0])
        self.last_frame = int(self.frames[-1])

    def view(self, vehicle_ids) -> LogView:
        """The rows of the given vehicles only (a provider's), for per-frame lookups without a mask."""
        keep = np.isin(self._cols["vehicle_id"], np.asarray(list(vehicle_ids), dtype=np.int64))
        return LogView(self.frames[keep], {k: v[keep] for k, v in self._cols.items()})

    def at(self, frame: int, vehicle_ids: np.ndarray | None = None) -> FrameSlice:
        """The log's vehicles at `frame`, optionally restricted to an id array (per step: `view`)."""
        lo, hi = np.searchsorted(self.frames, [frame, frame + 1])
        cols = {k: v[lo:hi] for k, v in self._cols.items()}
        if vehicle_ids is not None:
            keep = np.isin(cols["vehicle_id"], vehicle_ids)
            cols = {k: v[keep] for k, v in cols.items()}
        return FrameSlice(**cols)

    def agent_log(self, vehicle_id: int):
        """The vehicle's `AgentLog` (kinematic states and actions of its track),
        computed once per process: building one costs ~10 ms, and a batch meets each vehicle many times."""
        cache = self.__dict__.setdefault("_agent_logs", {})
        vid = int(vehicle_id)
        if vid not in cache:
            cache[vid] = AgentLog.of(self.track(vid))
        return cache[vid]

    def track(self, vehicle_id: int):
        try:
            return self.tracks[int(vehicle_id)]
        except KeyError:
            raise KeyError(f"vehicle {vehicle_id} is not in the log") from None


class LogView:
    """Some vehicles' rows of a `LogIndex` (`LogIndex.view`), in its frame order: a frame's rows are one
    slice of each column, so a provider's per-step lookup gathers nothing."""

    def __init__(self, frames: np.ndarray, cols: dict[str, np.ndarray]) -> None:
        self.frames = frames
        self._cols = cols

    def at(self, frame: int) -> FrameSlice:
        """These vehicles' rows at `frame` (views of the columns)."""
        lo, hi = np.searchsorted(self.frames, [frame, frame + 1]).tolist()
        return FrameSlice(**{k: v[lo:hi] for k, v in self._cols.items()})


@dataclass(frozen=True)
class AgentLog:
    """What the runtime needs of an agent's logged track."""

    vehicle_id: int
    """NGSIM id (-1 for none)."""
    first: int
    """Frame of `states[0]`."""
    states: np.ndarray
    """(T-1, 5) float64 kinematic states consistent with the log (rear centre, unit heading, speed)."""
    actions: np.ndarray
    """(T-2, 2) the log's own actions between consecutive states (a0 [m/s^2], a1 [rad/s])."""
    v_class: int = 2
    """NGSIM vehicle class (1 motorcycle, 2 car, 3 truck)."""
    lane: int = 1
    """NGSIM lane at the first logged frame (the route: ramp or mainline)."""

    @staticmethod
    def of(track) -> AgentLog:
        states = log_states(track.rear, track.heading)
        return AgentLog(int(track.vehicle_id), int(track.frames[0]), states, log_actions(states),
                        int(track.v_class), int(track.lane[0]))

    def state_at(self, frame: int) -> np.ndarray | None:
        """The logged state at `frame`, or None outside the log."""
        i = frame - self.first
        return self.states[i] if 0 <= i < len(self.states) else None

    def action_at(self, frame: int) -> np.ndarray:
        """The log's action at `frame` ((2,) NaN outside the log)."""
        i = frame - self.first
        return self.actions[i] if 0 <= i < len(self.actions) else np.full(2, np.nan)
