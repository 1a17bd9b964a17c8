"""The one judge of an episode's steps (`Judge`): for every acting agent, the ego and controlled traffic
alike, whether it crashed, left the road or arrived, and the counters the record keeps of it.

The ego is judged under the key's protocol: 'strict' (oriented-box collisions with every other vehicle,
a footprint corner outside the drivable area is off-road, success when its front passes the success
line) or the reference code's ('ppuu', 'v'; `cosim.runtime.protocols`: pixel collisions of a shrunk footprint,
reference-point off-road, the rear at `protocols.SUCCESS_REAR_X`).  Controlled traffic is judged by the
strict rules against everyone but the ego: a car touching the ego is the ego's crash, counted once, as
the ego's; traffic that crashes into anything else or leaves the road is removed and counted
(`traffic_collisions`, `traffic_off_road`, each named in `traffic_events`), and the episode goes on.

Success line: the evaluated section ends where the log no longer fills the raster ahead: the log covers
x <= 503 m (the study area), the raster looks `RasterSpec.length / 2` = 36.1 m ahead of the ego's centre,
so beyond x = 503 - 36.1 = 466.9 m the ego would see empty road where the log has cars (PPUU uses the same
rule on its screen).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cosim.runtime import collision, protocols
from cosim.runtime.step import stack_rows
from cosim.sim.ego import EGO_ID
from cosim.sim.network import RoadMap
from cosim.sim.sumo import SumoSession, VehicleStates
from cosim.sim.traffic.controlled import AgentGroup
from ppuu.observation import FRONT, REAR, shift
from ppuu.raster_spec import DEFAULT_SPEC

STUDY_END_X = 503.0
"""End of the NGSIM study area [m]."""
SUCCESS_X = STUDY_END_X - DEFAULT_SPEC.length / 2
"""The ego succeeds when its front passes this x [m] (see the module docstring)."""
CRASH_WINDOW_X = 15.0
"""Broad phase of the crash test: no vehicle is longer than 30 m, so a box whose centre is farther than
half the agent's length plus this [m] along x cannot touch it ..."""
CRASH_WINDOW_Y = 5.0
"""... nor one farther than this [m] across (the road runs along x)."""


@dataclass(eq=False)
class Judge:
    """The judge of one episode and its counters (what the record summarises of the crashes).

    Mutable by design: one per episode, its counters grow as the steps are judged (`step`, and
    `drop_bad_actions` for the traffic actions that are not finite)."""

    roadmap: RoadMap
    """The drivable area (off-road tests)."""
    protocol: str
    """The ego's protocol: 'strict', 'ppuu' or 'v' (`cosim.runtime.protocols`); traffic is always strict."""
    tolerance: float = 0.0
    """Oriented boxes must overlap by more than this [m] on every axis to count as a crash."""
    success_x: float | None = None
    """The ego succeeds when its front passes this x [m]; None: the protocol's line (strict: the front
    at SUCCESS_X; 'ppuu' and 'v': the rear at `protocols.SUCCESS_REAR_X`)."""
    collision: tuple[str, str] = field(default=("", ""), init=False)
    """The ego's crash: (kind 'ahead' / 'behind' / 'side', the other vehicle's id); empty without one."""
    pixel_collision: bool = field(default=False, init=False)
    """A pixel collision happened (protocol 'v', where it need not end the episode)."""
    ahead_collision: bool = field(default=False, init=False)
    """V's geometric ahead collision happened (protocol 'v': success_alt is then False)."""
    sumo_collisions: int = field(default=0, init=False)
    """Steps on which SUMO's own collision list named the ego (a cross-check of the oriented boxes)."""
    traffic_collisions: int = field(default=0, init=False)
    """Controlled traffic crashes (a pair of agents counts once) and agents removed for a bad action."""
    traffic_off_road: int = field(default=0, init=False)
    """Controlled traffic agents removed with a footprint corner off the road."""
    traffic_events: list[tuple] = field(default_factory=list, init=False)
    """(frame, 'collision' | 'off_road' | 'bad_action', vehicle id(s), front x [m], front y [m]) of
    every controlled traffic vehicle removed (by the judge, or for a non-finite action), for inspection
    (the record keeps the counts)."""

    def step(self, agents: list[AgentGroup], everyone: VehicleStates, offsets: list[int],
             session: SumoSession, frame: int) -> tuple[str | None, bool]:
        """The one judge of the step just simulated, for every acting agent (the ego from its take-over,
        each traffic agent from its controller's): -> (the ego's outcome or None to go on, whether any
        traffic agent was removed).

        Broad phase for all agents at once (a window along and across the road, then bounding circles),
        so the exact tests run on the few pairs that could touch; an agent's own box is its kinematic
        state's, the others' boxes are their reported states.  The ego is judged against everyone under
        the key's protocol (strict: oriented boxes, footprint corners on the road, its front past the
        success line; 'ppuu' / 'v': `_reference`).  Traffic agents are judged against everyone but the
        ego (a crash with the ego is the ego's), by the strict rules: every agent in a crash leaves
        (a provider's vehicle stays with its provider), as does one with a corner off the road or past
        its group's end (`AgentGroup.leaving`); the episode goes on."""
        ego, traffic = agents[0], agents[1:]
        if ego.k and any(EGO_ID in pair for pair in session.collisions()):
            self.sumo_collisions += 1  # SUMO's own list: a cross-check of the ego's collisions
        own = stack_rows([off + np.arange(g.k) for g, off in zip(agents, offsets, strict=True)])
        remove: set[int] = set()
        outcome = None
        if len(own):
            centres = stack_rows([g.centres(g.k) for g in agents])
            n_prov = len(everyone) - 1 - sum(g.n for g in traffic)
            outcome = self._agents(ego, everyone, own, centres, n_prov, remove, frame)
        removed = False
        for g, off in zip(traffic, offsets[1:], strict=True):
            rows = {i - off for i in remove if off <= i < off + g.n} | set(g.leaving(frame))
            if rows:
                g.remove(sorted(rows))
                removed = True
        return outcome, removed

    def _agents(self, ego: AgentGroup, everyone: VehicleStates, own: np.ndarray, centres: np.ndarray,
                n_prov: int, remove: set[int], frame: int) -> str | None:
        """`step` on the acting agents, rows `own` (a,) of `everyone` (the ego's first where it acts),
        with geometric centres (a, 2) [m] from their kinematic states; `everyone`'s rows from n_prov on are
        controlled agents, the ego the last.  -> the ego's outcome; traffic agents to remove are added to
        `remove` (indices into `everyone`)."""
        a, e = len(own), int(ego.k)  # judged agents; e: 1 where the first of them is the ego
        heading, length, width = everyone.heading[own], everyone.length[own], everyone.width[own]
        c = everyone.centre
        d = c[None] - centres[:, None]  # (a, V, 2)
        cand = ((np.abs(d[..., 0]) < 0.5 * length[:, None] + CRASH_WINDOW_X)
                & (np.abs(d[..., 1]) < CRASH_WINDOW_Y))
        cand[np.arange(a), own] = False
        cand[e:, len(everyone) - 1] = False  # the ego (the last row, acting or not) is no traffic crash
        ai, b = np.nonzero(cand)  # row-major: per agent, the others in index order
        strict = self.protocol == "strict"
        outcome, ego_hit = None, False
        if len(ai):
            reach = 0.5 * (np.hypot(everyone.length[b], everyone.width[b]) + np.hypot(length[ai], width[ai]))
            dd = d[ai, b]
            close = dd[:, 0] * dd[:, 0] + dd[:, 1] * dd[:, 1] < reach * reach
            ai, b = ai[close], b[close]
            exact = ai >= (0 if strict else e)  # pairs the oriented-box test decides
            hit = np.zeros(len(ai), dtype=bool)
            if exact.any():
                s, o = ai[exact], b[exact]
                hit[exact] = collision.overlaps_pairs(
                    centres[s], heading[s], length[s], width[s], c[o], everyone.heading[o],
                    everyone.length[o], everyone.width[o], tolerance=self.tolerance)
            if hit.any():
                ego_hit = self._crashes(ai, b, hit, own, e, strict, centres, heading, length, everyone,
                                        n_prov, remove, frame)
                outcome = "collision" if ego_hit else None
        if e and not strict:
            outcome = self._reference(ego, everyone, b[ai == 0])
        # Off-road: a footprint corner outside the drivable area (the ego's test under 'strict' only, and
        # only where it did not crash; traffic agents that crashed have left already).
        test = [r for r in range(e, a) if int(own[r]) not in remove]
        if e and strict and not ego_hit:
            test.insert(0, 0)
        if test:
            t = np.array(test)
            corners = collision.box_corners(centres[t], heading[t], length[t], width[t])
            inside = self.roadmap.contains(corners.reshape(-1, 2)).reshape(-1, 4).all(1)
            for r in t[~inside].tolist():
                if r < e:
                    outcome = "off_road"
                    continue
                i = int(own[r])
                self.traffic_off_road += 1
                self.traffic_events.append((frame, "off_road", everyone.ids[i], *everyone.front[i].tolist()))
                remove.add(i)
        if e and strict and outcome is None:
            line = SUCCESS_X if self.success_x is None else self.success_x
            if shift(ego.state[0, :2], ego.state[0, 2:4], ego.length[0], REAR, FRONT)[0] >= line:
                outcome = "success"
        return outcome

    def _crashes(self, ai: np.ndarray, b: np.ndarray, hit: np.ndarray, own: np.ndarray, e: int, strict: bool,
                 centres: np.ndarray, heading: np.ndarray, length: np.ndarray, everyone: VehicleStates,
                 n_prov: int, remove: set[int], frame: int) -> bool:
        """The crashes among the pairs (agent ai[p] of the judged rows, row b[p] of `everyone`) that `hit`:
        the ego's first one (under 'strict') is its collision, classified and named; each pair of a
        traffic agent is counted once and its agents are added to `remove`.  -> whether the ego crashed."""
        ego_hit = False
        if e and strict:
            first = np.flatnonzero(hit & (ai == 0))
            if len(first):
                j = int(b[first[0]])
                kind = collision.classify(centres[0], heading[0], length[0], everyone.centre[j])
                self.collision = (kind, everyone.ids[j])
                ego_hit = True
        traffic_hits = hit & (ai >= e)
        pairs = {(min(x, y), max(x, y)) for x, y in zip(own[ai[traffic_hits]].tolist(),
                                                       b[traffic_hits].tolist(), strict=True)}
        for x, y in sorted(pairs):
            self.traffic_collisions += 1
            self.traffic_events.append((frame, "collision", (everyone.ids[x], everyone.ids[y]),
                                        *everyone.front[x].tolist()))
            # Every agent involved leaves (acting or still following its log); a replayed or SUMO-driven
            # vehicle stays with its provider.
            remove.update(i for i in (x, y) if i >= n_prov)
        return ego_hit

    def _reference(self, ego: AgentGroup, others: VehicleStates, near: np.ndarray) -> str | None:
        """The judge of the reference protocols ('ppuu', 'v'; `cosim.runtime.protocols`): pixel collisions of
        the shrunk footprint (under 'v' ending the episode only together with an ahead collision),
        reference-point off-road, the rear at SUCCESS_REAR_X.  near: indices of `others` that passed the
        broad phase (`step`), in index order."""
        state = ego.state[0]
        centre = ego.centres(1)[0]
        heading = state[2:4]
        length, width = float(ego.length[0]), float(ego.width[0])
        if len(near):
            pixel = collision.pixel_collisions(centre, heading, length, width, float(state[4]),
                                               others.centre[near], others.heading[near],
                                               others.length[near], others.width[near])
            if pixel.any():
                j = near[np.flatnonzero(pixel)[0]]
                if not self.pixel_collision:
                    self.collision = (collision.classify(centre, heading, length, others.centre[j]),
                                       others.ids[j])
                self.pixel_collision = True
                if self.protocol == "ppuu":
                    return "collision"
            rears = shift(others.front[near], others.heading[near], others.length[near], FRONT, REAR)
            ahead = collision.ahead_collisions(state[:2], length, width, rears, others.length[near],
                                               others.width[near])
            if ahead.any():
                self.ahead_collision = True
                if pixel.any():
                    self.collision = ("ahead", others.ids[near[np.flatnonzero(ahead)[0]]])
                    return "collision"
        if not self.roadmap.contains(state[None, :2]).all():
            return "off_road"
        if self.success_x is None:
            if state[0] > protocols.SUCCESS_REAR_X:
                return "success"
        elif shift(state[:2], heading, length, REAR, FRONT)[0] >= self.success_x:
            return "success"
        return None

    def drop_bad_actions(self, g: AgentGroup, actions: np.ndarray, finite: np.ndarray,
                         frame: int) -> np.ndarray:
        """Remove group `g`'s acting agents whose action row is not finite, as crashed agents (counted in
        `traffic_collisions`, each named in `traffic_events`); -> the actions (k', 2) of the rows left, in
        their new row order."""
        by_id = {g.ids[r]: actions[r] for r in np.flatnonzero(finite).tolist()}
        bad = np.flatnonzero(~finite).tolist()
        for r in bad:
            front = shift(g.state[r, :2], g.state[r, 2:4], g.length[r], REAR, FRONT)
            self.traffic_collisions += 1
            self.traffic_events.append((frame, "bad_action", g.ids[r], *np.asarray(front, float).tolist()))
        g.remove(bad)
        return np.array([by_id[g.ids[r]] for r in range(g.k)], dtype=np.float64).reshape(g.k, 2)

