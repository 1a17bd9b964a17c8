"""The slots' demand: the three I-80 slots (`SlotSpec`, `SLOTS`)
with their bottleneck schedules (`bottleneck_speed`), and the SUMO route file of a slot (`demand_xml`).
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass, field

import numpy as np

from cosim.sim.drivers import VehicleMix

_MAIN_ROUTE = ("up", "main1", "aux", "main2", "down")
_RAMP_ROUTE = ("ramp", "aux", "main2", "down")
_MIN_BOTTLENECK_SPEED = 0.5  # [m/s]; a limit of 0 would stop the downstream edge for good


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

    # The comment below names the module as it was before cosim.record became a package: the route
    # file's sha256 is in every recording's sidecar (demand_sha256), so its text stays as it was.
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


def bottleneck_speed(spec: SlotSpec, t: float) -> float:
    """Speed limit [m/s] of the bottleneck edge at simulation time t [s] (29.06 before the schedule)."""
    base = 29.06
    for t_from, v in sorted(spec.bottleneck):
        if t_from <= t + 1e-9:
            base = v
    if spec.wave_amplitude > 0 and spec.bottleneck and t >= min(spec.bottleneck)[0]:
        base += spec.wave_amplitude * math.sin(2.0 * math.pi * t / spec.wave_period_s)
    return float(min(29.06, max(_MIN_BOTTLENECK_SPEED, base)))
