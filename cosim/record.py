"""Recorded SUMO traffic on the I-80 net, written as NGSIM-format slot files.

The real NGSIM I-80 files cannot be downloaded here, so SUMO produces stand-ins with the same format,
the same 10 Hz sampling, the same study area and a congestion pattern like the real slots':

- demand: Poisson arrivals per mainline lane plus the Powell Street on-ramp (`SlotSpec`), a vehicle mix
  of cars, trucks and motorcycles with NGSIM-like sizes (`VehicleMix`), written as a SUMO route file by
  `demand_xml` (deterministic for a seed);
- congestion comes from a downstream bottleneck, a lower speed limit on the `down` buffer edge
  (sumo-notes §3), scheduled per slot, so queues spill back through the merge as on the real road;
- the session uses the pinned options of DESIGN.md §6 (`cosim.sumo.SumoSession`) with LC2013 and a 3 s
  lane-change duration, so every lane change is continuous; each vehicle's lateral speed is kept
  proportional to its forward speed (`VehicleMix.lat_speed_factor`), so that cars crawling in a jam
  do not slide sideways;
- after a warm-up, every vehicle whose front bumper is inside the study area x in [0, 503] m (the ramp
  included) is written every 0.1 s, with NGSIM's Preceding / Following / Space_Headway /
  Time_Headway computed from the recorded positions.

Conversions (NGSIM is in feet, positions are the front-bumper centre):
Local_X = -y / 0.3048, Local_Y = x / 0.3048, Global_X = GLOBAL_ORIGIN_FT[0] + Local_X,
Global_Y = GLOBAL_ORIGIN_FT[1] + Local_Y (a fixed translation, not the real State Plane frame),
Global_Time = slot start (epoch ms, 2005-04-13, the day of the NGSIM I-80 collection) + 100 ms per frame.

`default_slot_path()` returns a short recording that exists, recording it once into a cache directory
the first time (deterministic: the file name carries a hash of everything that determines its content).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import fcntl
import functools
import hashlib
import json
import logging
import math
import os
import sys
import tempfile
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim.errors import InputError
from cosim.network import DEFAULT_NET, RAMP_LANE, RoadMap
from cosim.ngsim import NGSIM_DTYPE, write_ngsim
from cosim.results import code_version
from cosim.sumo import STEP_LENGTH, SumoConfig, SumoSession
from ppuu.checkpoints import sha256_file

logger = logging.getLogger(__name__)

FT = 0.3048
"""Metres per foot."""
GLOBAL_ORIGIN_FT = (6042000.0, 2133000.0)
"""(Global_X, Global_Y) [ft] of the world origin: a fixed offset in the range of the real I-80 files'
California State Plane coordinates, so that Global_* columns look plausible.  Not a real projection."""
NO_HEADWAY_S = 9999.99
"""Time_Headway written when there is no leader or the vehicle stands still (NGSIM's convention)."""
HALTING_SPEED = 0.1
"""Speed [m/s] below which a vehicle counts as halting (SUMO's threshold)."""
DEFAULT_SEED = 1
"""Seed of the bundled short recording."""
DEFAULT_MINUTES = 2.0
"""Length of the bundled short recording [min]."""
CACHE_ENV = "I80_COSIM_CACHE"
"""Environment variable overriding the cache directory of `default_slot_path`."""

_MAIN_ROUTE = ("up", "main1", "aux", "main2", "down")
_RAMP_ROUTE = ("ramp", "aux", "main2", "down")
_BOTTLENECK_EDGE = "down"
_BOTTLENECK_EVERY = 10  # steps between updates of the bottleneck's speed limit (1 s)
_MIN_BOTTLENECK_SPEED = 0.5  # [m/s]; a limit of 0 would stop the downstream edge for good
_VCLASS_CODE = {"motorcycle": 1, "passenger": 2, "hov": 2, "truck": 3}


# -- specifications ------------------------------------------------------------------------------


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


@dataclass(frozen=True)
class SlotSpec:
    """One recorded slot: demand, bottleneck schedule and warm-up."""

    name: str
    """NGSIM-style slot name "HHMM-HHMM" (4 pm clock, e.g. "0500-0515" = 17:00-17:15 local time)."""
    lane_flow_vph: tuple[float, float, float, float, float, float]
    """Mean arrival rate per mainline lane [veh/h], NGSIM lanes 1 (HOV, left) .. 6 (right)."""
    ramp_flow_vph: float
    """Mean arrival rate on the Powell Street on-ramp [veh/h]."""
    bottleneck: tuple[tuple[float, float], ...]
    """Schedule of the downstream bottleneck: (time [s] since the simulation start, speed limit [m/s]
    of the `down` edge from then on).  Empty: no bottleneck (29.06 m/s throughout)."""
    warmup_s: float
    """Simulated time [s] before the first recorded frame (the network fills, queues form)."""
    wave_amplitude: float = 0.0
    """Amplitude [m/s] of a sinusoidal swing of the bottleneck's speed limit around the schedule:
    stop-and-go waves arriving from downstream, as on the real road.  0: a steady bottleneck."""
    wave_period_s: float = 120.0
    """Period [s] of that swing."""
    mix: VehicleMix = field(default_factory=VehicleMix)
    """Vehicle classes and sizes."""

    def start_epoch_ms(self) -> int:
        """Global_Time [ms since 1970, UTC] of the slot start: 2005-04-13, pm clock, PDT (UTC-7)."""
        hh, mm = int(self.name[:2]), int(self.name[2:4])
        start = _dt.datetime(2005, 4, 13, 12 + hh, mm, tzinfo=_dt.timezone(_dt.timedelta(hours=-7)))
        return int(start.timestamp() * 1000)


SLOTS: dict[str, SlotSpec] = {
    # Moderate flow at first; the bottleneck appears with the first frame and tightens twice, so a
    # queue builds up through the merge during the slot (the real 0400-0415 slot is the transition
    # into congestion).
    "0400-0415": SlotSpec(
        name="0400-0415",
        lane_flow_vph=(1400.0, 1400.0, 1350.0, 1300.0, 1250.0, 1200.0),
        ramp_flow_vph=600.0,
        bottleneck=((120.0, 16.0), (360.0, 12.0), (600.0, 10.0)),
        warmup_s=120.0,
        wave_amplitude=6.0,
        wave_period_s=150.0,
    ),
    # Stop-and-go through the merge from the first frame: the queue has formed during the warm-up.
    "0500-0515": SlotSpec(
        name="0500-0515",
        lane_flow_vph=(1550.0,) * 6,
        ramp_flow_vph=900.0,
        bottleneck=((0.0, 11.0),),
        warmup_s=300.0,
        wave_amplitude=8.0,
        wave_period_s=150.0,
    ),
    # The heaviest congestion: a tighter bottleneck and more ramp traffic.
    "0515-0530": SlotSpec(
        name="0515-0530",
        lane_flow_vph=(1550.0,) * 6,
        ramp_flow_vph=1000.0,
        bottleneck=((0.0, 8.5),),
        warmup_s=300.0,
        wave_amplitude=7.0,
        wave_period_s=150.0,
    ),
}
"""The three I-80 slots, with growing congestion."""


def slot_spec(name: str) -> SlotSpec:
    """The SlotSpec of a slot name in SLOTS, or a ValueError listing the known ones."""
    try:
        return SLOTS[name]
    except KeyError:
        raise ValueError(f"unknown slot {name!r}: expected one of {', '.join(SLOTS)}") from None


@dataclass(frozen=True)
class TrackingNoise:
    """Position noise that mimics video tracking: per vehicle, an AR(1) process per axis."""

    lateral_sd_ft: float = 0.3
    """Standard deviation of the Local_X error [ft]."""
    longitudinal_sd_ft: float = 1.0
    """Standard deviation of the Local_Y error [ft]."""
    correlation_s: float = 1.0
    """Correlation time [s] of the error (AR(1) coefficient exp(-0.1 / correlation_s) per frame)."""


# -- demand --------------------------------------------------------------------------------------


def _clipped_normal(rng: np.random.Generator, mean: float, sd: float, lo: float, hi: float,
                    n: int) -> np.ndarray:
    return np.clip(rng.normal(mean, sd, n), lo, hi)


def demand_xml(spec: SlotSpec, end_s: float, seed: int, hov_lane: bool = False) -> str:
    """The SUMO route file (vTypes, routes, Poisson flows) of a slot, as text.  Deterministic in seed.

    end_s [s] is the simulation time at which the flows stop.  hov_lane: the net restricts NGSIM lane
    1 to HOVs (i80_hov.net.xml); its flow then carries cars of vClass "hov" and motorcycles (a
    passenger car inserted onto the restricted lane is a fatal SUMO error).
    """
    mix = spec.mix
    shares = np.array([mix.car_share, mix.truck_share, mix.moto_share])
    if (shares < 0).any() or shares.sum() <= 0:
        raise ValueError(f"slot {spec.name}: vehicle shares must be >= 0 and not all 0, got {shares}")
    shares = shares / shares.sum()
    if len(spec.lane_flow_vph) != 6 or min(spec.lane_flow_vph) < 0 or spec.ramp_flow_vph < 0:
        raise ValueError(f"slot {spec.name}: need 6 non-negative lane flows and a ramp flow")
    rng = np.random.default_rng([seed, 0x1800])  # sizes only; SUMO's own --seed draws the rest
    n_car, n_truck, n_moto = mix.types_per_class
    car_l = _clipped_normal(rng, *mix.car_length, n_car)
    car_w = _clipped_normal(rng, *mix.car_width, n_car)
    car_tau = _clipped_normal(rng, *mix.car_tau, n_car)
    truck_l = rng.uniform(*mix.truck_length, n_truck)
    lat = f'maxSpeedLat="{mix.lat_speed_max:.4f}"'

    def cars(prefix: str, vclass: str, share: float) -> list[str]:
        return [
            f'        <vType id="{prefix}{i:02d}" vClass="{vclass}" length="{car_l[i]:.2f}" '
            f'width="{car_w[i]:.2f}" minGap="2.0" accel="2.6" decel="4.5" emergencyDecel="9.0" '
            f'sigma="0.5" tau="{car_tau[i]:.2f}" speedFactor="normc(1.0,0.1,0.8,1.2)" '
            f'{lat} probability="{share / n_car:.6f}"/>'
            for i in range(n_car)
        ]

    def motos(prefix: str, share: float) -> list[str]:
        return [
            f'        <vType id="{prefix}{i:02d}" vClass="motorcycle" length="{mix.moto_length:.2f}" '
            f'width="{mix.moto_width:.2f}" minGap="1.5" accel="3.5" decel="6.0" emergencyDecel="9.0" '
            f'sigma="0.5" tau="{mix.moto_tau:.2f}" speedFactor="normc(1.05,0.1,0.8,1.25)" '
            f'{lat} probability="{share / n_moto:.6f}"/>'
            for i in range(n_moto)
        ]

    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f"<!-- I-80 demand of slot {spec.name}, seed {seed} (cosim/record.py) -->", "<routes>"]
    lines.append('    <vTypeDistribution id="mix">')
    lines += cars("car", "passenger", shares[0])
    for i in range(n_truck):
        lines.append(
            f'        <vType id="truck{i:02d}" vClass="truck" length="{truck_l[i]:.2f}" '
            f'width="{mix.truck_width:.2f}" minGap="2.5" accel="1.3" decel="4.0" emergencyDecel="7.0" '
            f'sigma="0.5" tau="{mix.truck_tau:.2f}" maxSpeed="27.0" '
            f'speedFactor="normc(0.95,0.05,0.8,1.1)" {lat} probability="{shares[1] / n_truck:.6f}"/>'
        )
    lines += motos("moto", shares[2])
    lines.append("    </vTypeDistribution>")
    if hov_lane:
        hov_share = shares[0] / (shares[0] + shares[2])
        lines.append('    <vTypeDistribution id="hov">')
        lines += cars("hov", "hov", hov_share)
        lines += motos("hovmoto", 1.0 - hov_share)
        lines.append("    </vTypeDistribution>")
    lines.append(f'    <route id="main" edges="{" ".join(_MAIN_ROUTE)}"/>')
    lines.append(f'    <route id="ramp" edges="{" ".join(_RAMP_ROUTE)}"/>')
    for ngsim_lane, q in enumerate(spec.lane_flow_vph, start=1):
        if q > 0:
            lines.append(
                f'    <flow id="lane{ngsim_lane}" type="{"hov" if hov_lane and ngsim_lane == 1 else "mix"}" '
                f'route="main" begin="0" end="{end_s:.1f}" '
                f'period="exp({q / 3600.0:.6f})" departLane="{6 - ngsim_lane}" departSpeed="max" '
                f'departPos="base"/>'
            )
    if spec.ramp_flow_vph > 0:
        lines.append(
            f'    <flow id="ramp" type="mix" route="ramp" begin="0" end="{end_s:.1f}" '
            f'period="exp({spec.ramp_flow_vph / 3600.0:.6f})" departLane="0" departSpeed="max" '
            f'departPos="base"/>'
        )
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


# -- recording -----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Recording:
    """A recorded slot: NGSIM rows plus the provenance written to the JSON sidecar."""

    rows: np.ndarray
    """(n,) structured array of `cosim.ngsim.NGSIM_DTYPE`, sorted by (vehicle_id, frame_id)."""
    meta: dict
    """Provenance and summary (JSON-serialisable)."""


@functools.lru_cache(maxsize=64)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:
    del size, mtime_ns  # part of the cache key only: a changed file is hashed again
    return sha256_file(Path(path))


def file_sha256(path: str | Path) -> str:
    """sha256 (hex) of a file's bytes, computed once per process per (path, size, mtime)."""
    p = Path(path).resolve()
    st = p.stat()
    return _sha256_cached(str(p), st.st_size, st.st_mtime_ns)


def sidecar_of(txt: str | Path) -> Path:
    """The provenance sidecar written beside a recording: <stem>.json for <stem>.txt."""
    txt = Path(txt)
    stem = txt.name[: -len(".txt")] if txt.name.endswith(".txt") else txt.name
    return txt.with_name(stem + ".json")


def verified_sha256(txt: str | Path) -> str:
    """sha256 of a trajectories file, checked against the `trajectories_sha256` of its sidecar where it
    has one (a recording; real NGSIM files have none).  Raises `SidecarMismatch` (an InputError) when the
    file is not the one its sidecar describes: truncated, cut short by a full disk, or edited."""
    txt = Path(txt)
    digest = file_sha256(txt)
    sidecar = sidecar_of(txt)
    if not sidecar.is_file():
        return digest
    try:
        expected = json.loads(sidecar.read_text(encoding="utf-8")).get("trajectories_sha256")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError) as exc:
        raise SidecarMismatch(f"{sidecar}: unreadable sidecar of {txt.name} ({type(exc).__name__}); "
                              "re-record the slot or delete the sidecar") from None
    if expected is not None and expected != digest:
        raise SidecarMismatch(
            f"{txt}: does not match the sha256 in its sidecar {sidecar.name} (truncated or edited?): "
            f"re-record it (make_dataset.py record) or, for a deliberate edit, delete the sidecar")
    return digest


class SidecarMismatch(InputError):
    """A recording whose bytes are not those its sidecar's sha256 describes."""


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


def bottleneck_speed(spec: SlotSpec, t: float) -> float:
    """Speed limit [m/s] of the bottleneck edge at simulation time t [s] (29.06 before the schedule)."""
    base = 29.06
    for t_from, v in sorted(spec.bottleneck):
        if t_from <= t + 1e-9:
            base = v
    if spec.wave_amplitude > 0 and spec.bottleneck and t >= min(spec.bottleneck)[0]:
        base += spec.wave_amplitude * math.sin(2.0 * math.pi * t / spec.wave_period_s)
    return float(min(29.06, max(_MIN_BOTTLENECK_SPEED, base)))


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


# -- files ---------------------------------------------------------------------------------------


def slot_file_names(slot: str) -> tuple[str, str]:
    """(trajectories file, sidecar) names of a slot, NGSIM style."""
    return f"trajectories-{slot}.txt", f"trajectories-{slot}.json"


def write_recording(rec: Recording, out_dir: str | Path, stem: str | None = None) -> tuple[Path, Path]:
    """Write rec as out_dir/<stem>.txt (NGSIM format) and out_dir/<stem>.json (provenance), both
    atomically.  stem defaults to "trajectories-<slot>"."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = stem or f"trajectories-{rec.meta['slot']}"
    txt, sidecar = out_dir / f"{stem}.txt", out_dir / f"{stem}.json"
    write_ngsim(txt, rec.rows)
    meta = dict(rec.meta, trajectories_sha256=sha256_file(txt))
    fd, tmp = tempfile.mkstemp(prefix=sidecar.name + ".", suffix=".tmp", dir=out_dir)
    with os.fdopen(fd, "w") as f:
        json.dump(meta, f, indent=2, sort_keys=True)
        f.write("\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, sidecar)
    return txt, sidecar


def cache_dir() -> Path:
    """Where `default_slot_path` keeps recordings (and the split cache): $I80_COSIM_CACHE or
    ~/.cache/i80-cosim, created on first use (a fresh machine has neither)."""
    env = os.environ.get(CACHE_ENV)
    path = Path(env) if env else Path.home() / ".cache" / "i80-cosim"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{path}: cache directory not writable ({exc.strerror or exc}); set "
                         f"{CACHE_ENV} to a writable directory") from None
    return path


def _recording_key(spec: SlotSpec, minutes: float, seed: int, net_file: Path) -> str:
    """Hash of everything that determines a recording's bytes: spec, duration, seed, net, this module's
    code and SUMO's version."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        sumo_version = version("libsumo")
    except PackageNotFoundError:  # pragma: no cover - libsumo is a dependency
        sumo_version = "unknown"
    h = hashlib.sha256()
    h.update(json.dumps(dataclasses.asdict(spec), sort_keys=True).encode())
    h.update(f"{minutes!r}|{seed}".encode())
    h.update(sha256_file(net_file).encode())
    h.update(Path(__file__).read_bytes())
    ngsim_src = Path(__file__).with_name("ngsim.py")
    if ngsim_src.is_file():  # the writer's formatting decides the bytes too
        h.update(ngsim_src.read_bytes())
    h.update(sumo_version.encode())
    return h.hexdigest()[:12]


def default_slot_path(slot: str = "0500-0515", minutes: float = DEFAULT_MINUTES,
                      seed: int = DEFAULT_SEED, net_file: str | Path = DEFAULT_NET,
                      progress: bool | None = None) -> Path:
    """Path of a recorded slot file that exists, recording it into `cache_dir()` on first use.

    The file name carries a hash of what determines its content, so a change of the code, the net or
    SUMO records a fresh file instead of reusing a stale one.  A cached file that does not match its
    sidecar's sha256 (cut short, edited) is recorded again.  Concurrent callers (a process pool) wait on
    a lock instead of recording twice.  The default 2-minute slot takes about 20-40 s once.  A cache
    directory that cannot be written raises `InputError` (one line naming it and $I80_COSIM_CACHE).
    A recording is announced on this module's logger (INFO; the command line shows it) and shows a
    tqdm bar on stderr when `progress` is True, or None (the default) and stderr is a terminal.
    """
    spec = slot_spec(slot)
    net_file = Path(net_file)
    key = _recording_key(spec, minutes, seed, net_file)
    out_dir = cache_dir()
    stem = f"trajectories-{slot}-{minutes:g}min-seed{seed}-{key}"
    path = out_dir / f"{stem}.txt"
    if _cached_recording_ok(path):
        return path
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        lock = open(out_dir / f"{stem}.lock", "w")  # held across the recording below
    except OSError as exc:
        raise InputError(f"{out_dir}: cache directory not writable ({exc.strerror or exc}); set "
                         f"{CACHE_ENV} to a writable directory") from None
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not _cached_recording_ok(path, warn=False):  # another process may have recorded it
                logger.info("recording slot %s (%g min after a %g s warm-up, seed %d) into %s, once",
                            slot, minutes, spec.warmup_s, seed, out_dir)
                show = _stderr_is_terminal() if progress is None else progress
                rec = record(spec, minutes=minutes, seed=seed, net_file=net_file, progress=show)
                try:
                    write_recording(rec, out_dir, stem=stem)
                except OSError as exc:
                    raise InputError(f"{out_dir}: cannot write the recording ({exc.strerror or exc}); set "
                                     f"{CACHE_ENV} to a writable directory") from None
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    verified_sha256(path)
    return path


def _stderr_is_terminal() -> bool:
    try:
        return sys.stderr is not None and sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed stderr
        return False


def _cached_recording_ok(path: Path, warn: bool = True) -> bool:
    """Whether a cached recording and its sidecar exist and agree (warns when they do not)."""
    if not (path.is_file() and sidecar_of(path).is_file()):
        return False
    try:
        verified_sha256(path)
    except SidecarMismatch as exc:
        if warn:
            warnings.warn(f"{exc}; recording it again", stacklevel=3)
        return False
    return True


def check_output_dir(out_dir: str | Path, names: Sequence[str], overwrite: bool = False) -> Path:
    """Check, before any simulation, that `names` can be written into `out_dir`: it is (or can be made) a
    directory, a file can be created in it, and none of `names` exists unless `overwrite`.  Raises
    `InputError` with one line naming the path otherwise; returns the directory (created if missing)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: --out must be a directory, this is a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"{out}: cannot write here ({exc.strerror or exc})") from None
    if not overwrite:
        for name in names:
            if (out / name).exists():
                raise InputError(f"{out / name}: exists; pass --force to overwrite it, or another --out")
    return out
