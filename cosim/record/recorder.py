"""`record`: run SUMO on a slot and return its NGSIM rows and provenance (`Recording`): the step loop,
study-area ids, NGSIM's Preceding / Following / headways, optional tracking noise, the summary.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.ngsim import NGSIM_DTYPE
from cosim.record.demand import SlotSpec, bottleneck_speed, demand_xml, slot_spec
from cosim.sim.drivers import LateralSpeedLimiter
from cosim.sim.network import DEFAULT_NET, RAMP_LANE, RoadMap
from cosim.sim.sumo import STEP_LENGTH, SumoConfig, SumoSession
from cosim.version import code_version
from ppuu.checkpoints import sha256_file
from ppuu.units import FOOT as FT

GLOBAL_ORIGIN_FT = (6042000.0, 2133000.0)
"""(Global_X, Global_Y) [ft] of the world origin: a fixed offset in the range of the real I-80 files'
California State Plane coordinates, so that Global_* columns look plausible.  Not a real projection."""
NO_HEADWAY_S = 9999.99
"""Time_Headway written when there is no leader or the vehicle stands still (NGSIM's convention)."""
HALTING_SPEED = 0.1
"""Speed [m/s] below which a vehicle counts as halting (SUMO's threshold)."""
DEFAULT_SEED = 1
"""Seed of the bundled short recording."""

_BOTTLENECK_EDGE = "down"
_BOTTLENECK_EVERY = 10  # steps between updates of the bottleneck's speed limit (1 s)
_VCLASS_CODE = {"motorcycle": 1, "passenger": 2, "hov": 2, "truck": 3}


@dataclass(frozen=True)
class TrackingNoise:
    """Position noise that mimics video tracking: per vehicle, an AR(1) process per axis."""

    lateral_sd_ft: float = 0.3
    """Standard deviation of the Local_X error [ft]."""
    longitudinal_sd_ft: float = 1.0
    """Standard deviation of the Local_Y error [ft]."""
    correlation_s: float = 1.0
    """Correlation time [s] of the error (AR(1) coefficient exp(-0.1 / correlation_s) per frame)."""


@dataclass(frozen=True, eq=False)
class Recording:
    """A recorded slot: NGSIM rows plus the provenance written to the JSON sidecar."""

    rows: np.ndarray
    """(n,) structured array of `cosim.ngsim.NGSIM_DTYPE`, sorted by (vehicle_id, frame_id)."""
    meta: dict
    """Provenance and summary (JSON-serialisable)."""


class _Columns:
    """Per-frame column blocks, concatenated once at the end."""

    NAMES = ("vehicle_id", "frame_id", "x", "y", "length", "width", "v_class", "speed", "accel",
             "lane_id", "preceding", "following", "space_headway", "time_headway")

    def __init__(self) -> None:
        self.blocks: dict[str, list[np.ndarray]] = {k: [] for k in self.NAMES}

    def add(self, **cols: np.ndarray) -> None:
        for k in self.NAMES:
            self.blocks[k].append(cols[k])

    def finish(self) -> dict[str, np.ndarray]:
        return {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in self.blocks.items()}


def _as_written(front: np.ndarray) -> np.ndarray:
    """World positions (n, 2) [m] rounded as the NGSIM file stores them (0.001 ft)."""
    return np.column_stack([np.round(front[:, 0] / FT, 3) * FT, -np.round(-front[:, 1] / FT, 3) * FT])


def _neighbours(vid: np.ndarray, lane: np.ndarray, front: np.ndarray, speed: np.ndarray):
    """Preceding / following ids (0 if none) in the same NGSIM lane, front-to-front spacing to the
    preceding vehicle [m] (0 if none) and time headway [s] (NO_HEADWAY_S if none or standing)."""
    n = len(vid)
    prec = np.zeros(n, dtype=np.int64)
    foll = np.zeros(n, dtype=np.int64)
    spacing = np.zeros(n)
    if n > 1:
        order = np.lexsort((front[:, 0], lane))  # by lane, then along the road
        same = lane[order][1:] == lane[order][:-1]
        ahead, behind = order[1:][same], order[:-1][same]
        prec[behind] = vid[ahead]
        foll[ahead] = vid[behind]
        spacing[behind] = np.linalg.norm(front[ahead] - front[behind], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        headway = np.where((prec > 0) & (speed > 0), spacing / speed, NO_HEADWAY_S)
    return prec, foll, spacing, np.minimum(headway, NO_HEADWAY_S)


def record(
    spec: SlotSpec | str,
    minutes: float = 15.0,
    seed: int = DEFAULT_SEED,
    *,
    net_file: str | Path = DEFAULT_NET,
    noise: TrackingNoise | None = None,
    progress: bool | Callable[[int, int], None] = False,
) -> Recording:
    """Simulate a slot and return its NGSIM rows.

    spec: a SlotSpec or the name of one in SLOTS.  minutes: recorded duration (after the warm-up).
    seed: SUMO's --seed and the seed of the vehicle sizes and the noise.  noise: optional tracking
    noise (off by default).  progress: True for a tqdm bar on stderr (over the simulated seconds,
    warm-up included), or a callback (frames done, total).
    """
    spec = slot_spec(spec) if isinstance(spec, str) else spec
    if minutes <= 0:
        raise ValueError(f"minutes must be positive, got {minutes}")
    net_file = Path(net_file)
    roadmap = RoadMap.load(net_file)
    x0, x1 = roadmap.x_range
    n_frames = int(round(minutes * 60.0 / STEP_LENGTH))
    warmup_steps = int(round(spec.warmup_s / STEP_LENGTH))
    end_s = spec.warmup_s + n_frames * STEP_LENGTH
    schedule = sorted(spec.bottleneck)
    noise_rng = np.random.default_rng([seed, 0x401E])

    bar = None
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=round((warmup_steps + n_frames) * STEP_LENGTH, 1), desc=f"record {spec.name}",
                   unit="sim s", file=sys.stderr, mininterval=0.5, leave=False,
                   bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]")
    tick = progress if callable(progress) else None

    cols = _Columns()
    ngsim_of: dict[str, int] = {}  # SUMO id -> NGSIM id of its current stay in the study area
    last_seen: dict[str, int] = {}
    static: dict[str, tuple[int, float, float]] = {}  # SUMO id -> (v_class, length, width)
    noise_state: dict[int, np.ndarray] = {}
    next_id = 1
    sumo_collisions = 0
    inserted = 0
    max_pending = 0
    halting_steps = 0
    counts_per_frame = np.zeros(n_frames, dtype=np.int64)

    with tempfile.TemporaryDirectory(prefix="i80-demand-") as tmp:
        demand = Path(tmp) / f"{spec.name}.rou.xml"
        hov_lane = any(lane.allow_hov_only for lane in roadmap.lanes)
        demand.write_text(demand_xml(spec, end_s, seed, hov_lane=hov_lane))
        demand_sha = sha256_file(demand)
        session = SumoSession(net_file, config=SumoConfig(seed=seed), route_files=[demand])
        with session:
            sim = session.sim
            veh = sim.vehicle
            options = session.command()[1:]
            version = sim.getVersion()[1]
            limiter = LateralSpeedLimiter(spec.mix)
            for step in range(warmup_steps + n_frames):
                if schedule and step % _BOTTLENECK_EVERY == 0:
                    sim.edge.setMaxSpeed(_BOTTLENECK_EDGE, bottleneck_speed(spec, step * STEP_LENGTH))
                session.step()
                inserted += sim.simulation.getDepartedNumber()
                sumo_collisions += sim.simulation.getCollidingVehiclesNumber()
                if bar is not None:
                    bar.update(STEP_LENGTH)
                ids = veh.getIDList()
                speed_all = np.array([veh.getSpeed(v) for v in ids])
                limiter.update(veh, ids, speed_all, sim.simulation.getArrivedIDList())
                frame = step - warmup_steps + 1  # NGSIM frames count from 1
                if frame < 1:
                    continue
                max_pending = max(max_pending, len(sim.simulation.getPendingVehicles()))
                if tick is not None:
                    tick(frame, n_frames)
                if not ids:
                    continue
                pos = np.array([veh.getPosition(v) for v in ids], dtype=np.float64)
                keep = np.flatnonzero((pos[:, 0] >= x0) & (pos[:, 0] <= x1))
                if len(keep) == 0:
                    continue
                sids = [ids[i] for i in keep]
                front = pos[keep]
                vid = np.empty(len(sids), dtype=np.int64)
                for j, s in enumerate(sids):
                    # A vehicle that left the area and came back starts a new NGSIM id, so every
                    # id's frames are continuous.
                    if s not in ngsim_of or last_seen.get(s) != frame - 1:
                        ngsim_of[s] = next_id
                        next_id += 1
                    last_seen[s] = frame
                    vid[j] = ngsim_of[s]
                    if s not in static:
                        static[s] = (
                            _VCLASS_CODE.get(sim.vehicletype.getVehicleClass(veh.getTypeID(s)), 2),
                            veh.getLength(s), veh.getWidth(s),
                        )
                speed = speed_all[keep]
                accel = np.array([veh.getAcceleration(s) for s in sids])
                info = np.array([static[s] for s in sids])
                if noise is not None:
                    front = front + _noise_step(noise, noise_rng, vid, noise_state)
                # Lane, leader and spacing from the positions as the file will hold them (3
                # decimals of a foot), so that a reader recomputing them gets the same answer.
                front = _as_written(front)
                lane, _, on_road = roadmap.locate(front)
                for j in np.flatnonzero(~on_road):  # noise can push a front bumper off the paint
                    lane[j] = roadmap.sumo_lane_to_ngsim(veh.getLaneID(sids[j]))
                prec, foll, spacing, headway = _neighbours(vid, lane, front, speed)
                cols.add(
                    vehicle_id=vid, frame_id=np.full(len(vid), frame, dtype=np.int64),
                    x=front[:, 0], y=front[:, 1], length=info[:, 1], width=info[:, 2],
                    v_class=info[:, 0].astype(np.int64), speed=speed, accel=accel,
                    lane_id=lane, preceding=prec, following=foll, space_headway=spacing,
                    time_headway=headway,
                )
                counts_per_frame[frame - 1] = len(vid)
                halting_steps += int((speed < HALTING_SPEED).sum())
            pending_end = len(sim.simulation.getPendingVehicles())
    if bar is not None:
        bar.close()

    c = cols.finish()
    order = np.lexsort((c["frame_id"], c["vehicle_id"]))
    c = {k: v[order] for k, v in c.items()}
    rows = np.zeros(len(order), dtype=NGSIM_DTYPE)
    uid, inverse, n_per = np.unique(c["vehicle_id"], return_inverse=True, return_counts=True)
    rows["vehicle_id"] = c["vehicle_id"]
    rows["frame_id"] = c["frame_id"]
    rows["total_frames"] = n_per[inverse]
    rows["global_time"] = spec.start_epoch_ms() + (c["frame_id"] - 1) * int(round(STEP_LENGTH * 1000))
    rows["local_x"] = np.round(-c["y"] / FT, 3) + 0.0  # + 0.0 turns -0.0 into 0.0
    rows["local_y"] = np.round(c["x"] / FT, 3) + 0.0
    rows["global_x"] = GLOBAL_ORIGIN_FT[0] + rows["local_x"]
    rows["global_y"] = GLOBAL_ORIGIN_FT[1] + rows["local_y"]
    rows["v_length"] = c["length"] / FT
    rows["v_width"] = c["width"] / FT
    rows["v_class"] = c["v_class"]
    rows["v_vel"] = c["speed"] / FT
    rows["v_acc"] = c["accel"] / FT
    rows["lane_id"] = c["lane_id"]
    rows["preceding"] = c["preceding"]
    rows["following"] = c["following"]
    rows["space_headway"] = c["space_headway"] / FT
    rows["time_headway"] = c["time_headway"]

    n_rows = len(rows)
    mean_count = float(counts_per_frame.mean()) if n_frames else 0.0
    n_lanes = 6
    study_km = (x1 - x0) / 1000.0
    classes = {name: int(np.unique(c["vehicle_id"][c["v_class"] == code]).size)
               for name, code in (("motorcycle", 1), ("auto", 2), ("truck", 3))}
    meta = {
        "format": "NGSIM trajectories (US-101/I-80 column layout), feet, 10 Hz",
        "slot": spec.name,
        "spec": dataclasses.asdict(spec),
        "seed": seed,
        "minutes": minutes,
        "frames": n_frames,
        "warmup_s": spec.warmup_s,
        "first_frame": 1,
        "global_time_start_ms": spec.start_epoch_ms(),
        "sumo_version": version,
        "sumo_options": options,
        "network": {"file": net_file.name, "sha256": sha256_file(net_file)},
        "demand_sha256": demand_sha,
        "noise": dataclasses.asdict(noise) if noise is not None else None,
        "frame_conventions": {
            "local_x_ft": "-y / 0.3048 (y: SUMO/world lateral, 0 = left edge of lane 1)",
            "local_y_ft": "x / 0.3048 (x: SUMO/world longitudinal, 0 = study-area entry)",
            "global_origin_ft": list(GLOBAL_ORIGIN_FT),
            "position": "front-bumper centre",
        },
        "code_version": code_version(),
        "counts": {
            "vehicles": int(uid.size),
            "rows": n_rows,
            "classes": classes,
            "inserted_total": inserted,
            "pending_max": max_pending,
            "pending_at_end": pending_end,
            "sumo_collisions": sumo_collisions,
            "ramp_vehicles": int(np.unique(c["vehicle_id"][c["lane_id"] == RAMP_LANE]).size),
        },
        "summary": {
            "mean_speed_mps": float(c["speed"].mean()) if n_rows else 0.0,
            "halting_share": halting_steps / n_rows if n_rows else 0.0,
            "mean_vehicles_in_area": mean_count,
            "density_veh_per_km_lane": mean_count / (study_km * n_lanes),
            "flow_veh_per_h_at_400m": _line_flow(c, x0 + 400.0, minutes),
        },
    }
    return Recording(rows=rows, meta=meta)


def _noise_step(noise: TrackingNoise, rng: np.random.Generator, vid: np.ndarray,
                state: dict[int, np.ndarray]) -> np.ndarray:
    """One frame of the AR(1) tracking error [m], (n, 2) in world (x, y), for vehicles `vid`."""
    rho = math.exp(-STEP_LENGTH / noise.correlation_s) if noise.correlation_s > 0 else 0.0
    sd = np.array([noise.longitudinal_sd_ft, noise.lateral_sd_ft]) * FT
    eps = rng.standard_normal((len(vid), 2)) * sd
    out = np.empty((len(vid), 2))
    for j, v in enumerate(vid):
        prev = state.get(int(v))
        # A new vehicle starts from the stationary distribution; later frames follow the AR(1).
        e = eps[j] if prev is None else rho * prev + math.sqrt(1.0 - rho * rho) * eps[j]
        state[int(v)] = e
        out[j] = e
    return out


def _line_flow(c: dict[str, np.ndarray], x_line: float, minutes: float) -> float:
    """Vehicles per hour whose front crosses x = x_line [m] (a virtual loop detector); c sorted by
    (vehicle_id, frame_id)."""
    if len(c["vehicle_id"]) < 2:
        return 0.0
    same = c["vehicle_id"][1:] == c["vehicle_id"][:-1]
    crossed = same & (c["x"][:-1] < x_line) & (c["x"][1:] >= x_line)
    return int(crossed.sum()) * 60.0 / minutes
