"""The parts of one co-simulation step that are not the loop (`cosim.runtime.episode`) or the judge
(`cosim.runtime.judge`): every vehicle of the step as one `VehicleStates` (`merge_states`, `stack_rows`), the
one neighbour search (`neighbours`), the log's future for the oracle predictor (`oracle_future`), what drove
each vehicle (`controller_labels`, for videos) and the step's timing (`StepClock`, `StepTimings`).

Functions of arrays and states only: nothing here holds an episode's state, so each is tested alone."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cosim.sim.sumo import VehicleStates
from cosim.sim.traffic.controlled import AgentGroup
from cosim.sim.traffic.log import LogIndex
from ppuu.observation import CENTRE, CONTEXT, FRONT, Neighbours, shift

NEIGHBOUR_RADIUS = 60.0
"""Vehicles whose centre is within this distance [m] of an agent's are its neighbours."""
LOG_CONTEXT = " (log context)"
"""Suffix of a controlled traffic vehicle's label while it still follows its log (its first CONTEXT
frames, before its controller takes over)."""


def controller_labels(others: VehicleStates, providers: list, parts: list[VehicleStates],
                      groups: list[AgentGroup]) -> tuple[str, ...]:
    """What drove each vehicle of `others` at this step (EpisodeTrace.labels).  A group's row drove
    itself from its log until it had CONTEXT frames; it moves under its controller's action from the step
    after it joined, when its age (frames recorded, this step's included) first exceeds CONTEXT."""
    label: dict[str, str] = {}
    for p, part in zip(providers, parts, strict=True):
        label.update(dict.fromkeys(part.ids, p.name))
    for g in groups:
        for r in range(g.n):
            label[g.ids[r]] = g.name if g.age[r] > CONTEXT else g.name + LOG_CONTEXT
    return tuple(label.get(i, "?") for i in others.ids)


def merge_states(parts: list[VehicleStates]) -> VehicleStates:
    """One `VehicleStates` of the parts' vehicles, in the parts' order (a single part is returned as is)."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return VehicleStates.empty()
    if len(parts) == 1:
        return parts[0]
    return VehicleStates(
        sum((p.ids for p in parts), ()),
        np.concatenate([p.front for p in parts]), np.concatenate([p.heading for p in parts]),
        np.concatenate([p.speed for p in parts]), np.concatenate([p.accel for p in parts]),
        np.concatenate([p.length for p in parts]), np.concatenate([p.width for p in parts]),
        sum((p.lane_id for p in parts), ()),
    )


def stack_rows(blocks: list[np.ndarray]) -> np.ndarray:
    """The groups' row blocks as one array (a single block as it is: no copy per step for the ego alone)."""
    return blocks[0] if len(blocks) == 1 else np.concatenate(blocks)


def neighbours(centres: np.ndarray, own: np.ndarray, everyone: VehicleStates,
               radius: float = NEIGHBOUR_RADIUS) -> tuple[Neighbours, np.ndarray]:
    """The one neighbour search: the vehicles of `everyone` whose centre is within `radius` [m] of each
    of n agents' geometric centres (n, 2) [m], in `everyone`'s order, padded to the largest count m.
    own (n,): each agent's own index in `everyone` (never its own neighbour).  -> (Neighbours (n, m),
    their indices (n, m) into `everyone`; padding rows hold arbitrary indices, `valid` False)."""
    n = len(centres)
    if len(everyone) == 0 or n == 0:
        z = np.zeros((n, 0))
        nb = Neighbours(np.zeros((n, 0, 2)), np.zeros((n, 0, 2)), z, z, z, z.astype(bool))
        return nb, np.zeros((n, 0), dtype=np.int64)
    c = everyone.centre
    d = c[None] - centres[:, None]
    near = np.einsum("nvk,nvk->nv", d, d) < radius * radius
    near[np.arange(n), own] = False
    if n == 1:  # the same indices as the sort below, without it (the ego alone: every replay step)
        order = np.flatnonzero(near[0])[None]
        valid = np.ones(order.shape, dtype=bool)
    else:
        m = int(near.sum(1).max())
        order = np.argsort(~near, axis=1, kind="stable")[:, :m]  # the near ones first, in index order
        valid = np.take_along_axis(near, order, axis=1)
    return Neighbours(c[order], everyone.heading[order], everyone.speed[order], everyone.length[order],
                      everyone.width[order], valid), order


def oracle_future(log: LogIndex, ids: list[tuple], frame: int, horizon: int) -> Neighbours:
    """The log's states of each agent's neighbours `ids[a]` (vehicle ids, str) at frames
    frame+1..frame+horizon: arrays (n, T, m, ...), m the largest neighbour count; a neighbour absent from
    the log at a frame (or padding) is invalid there, with heading (1, 0), unit size and zero speed."""
    n, m = len(ids), max((len(i) for i in ids), default=0)
    centre = np.zeros((n, horizon, m, 2))
    heading = np.tile([1.0, 0.0], (n, horizon, m, 1))
    speed, length, width = np.zeros((n, horizon, m)), np.ones((n, horizon, m)), np.ones((n, horizon, m))
    valid = np.zeros((n, horizon, m), dtype=bool)
    for a, agent_ids in enumerate(ids):
        vids = np.array([int(i) for i in agent_ids], dtype=np.int64)
        order = {v: k for k, v in enumerate(vids.tolist())}
        sorted_ids = np.sort(vids)
        for t in range(horizon):
            rows = log.at(frame + 1 + t, sorted_ids)
            for r, vid in enumerate(rows.vehicle_id.tolist()):
                k = order[vid]
                centre[a, t, k] = shift(rows.front[r], rows.heading[r], rows.length[r], FRONT, CENTRE)
                heading[a, t, k] = rows.heading[r]
                speed[a, t, k], length[a, t, k], width[a, t, k] = rows.speed[r], rows.length[r], rows.width[r]
                valid[a, t, k] = True
    return Neighbours(centre, heading, speed, length, width, valid)


@dataclass
class StepTimings:
    """Accumulated wall time [ms] of the parts of the controlled steps (the bench's breakdown)."""

    advance: float = 0.0
    """Kinematic steps, log states, traffic entries."""
    place: float = 0.0
    """Providers' and agents' placement (moveToXY, add, remove)."""
    sumo: float = 0.0
    """simulationStep."""
    judge: float = 0.0
    """Reading the providers' states, crash / off-road / exit tests, removals."""
    render: float = 0.0
    """The batched render and the ring buffers."""
    observe: float = 0.0
    """Observations: neighbours, lane frame, context views."""
    traffic_act: float = 0.0
    """The traffic controllers' `act` calls."""
    steps: int = 0


class StepClock:
    """The timing of one step as a context manager, so that the loop reads as the loop:
    `with clock("judge"): ...` adds the block's wall time [ms] to that part of the step (a part may be
    entered several times; blocks do not nest); `commit` adds the step's parts to a `StepTimings`."""

    __slots__ = ("start", "parts", "_part", "_t0")

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.parts = dict.fromkeys(STEP_PARTS, 0.0)
        self._part = ""
        self._t0 = 0.0

    def __call__(self, part: str) -> StepClock:
        self._part = part
        return self

    def __enter__(self) -> None:
        self._t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.parts[self._part] += (time.perf_counter() - self._t0) * 1e3

    def elapsed_ms(self) -> float:
        """Wall time [ms] since the step began."""
        return (time.perf_counter() - self.start) * 1e3

    def commit(self, timings: StepTimings) -> None:
        for part, ms in self.parts.items():
            setattr(timings, part, getattr(timings, part) + ms)
        timings.steps += 1


STEP_PARTS = tuple(f for f in StepTimings.__dataclass_fields__ if f != "steps")
"""The timed parts of a step (`StepTimings`' fields but the count)."""
