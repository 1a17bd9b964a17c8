"""Recorded SUMO traffic on the I-80 net, written as NGSIM-format slot files.

The real NGSIM I-80 files cannot be downloaded here, so SUMO produces stand-ins with the same format,
the same 10 Hz sampling, the same study area and a congestion pattern like the real slots':

- demand: Poisson arrivals per mainline lane plus the Powell Street on-ramp (`SlotSpec`), a vehicle mix
  of cars, trucks and motorcycles with NGSIM-like sizes (`cosim.sim.drivers.VehicleMix`), written as a SUMO
  route file by `demand_xml` (deterministic for a seed);
- congestion comes from a downstream bottleneck, a lower speed limit on the `down` buffer edge
  (sumo-notes §3), scheduled per slot, so queues spill back through the merge as on the real road;
- the session uses the pinned options of DESIGN.md §6 (`cosim.sim.sumo.SumoSession`) with LC2013 and a 3 s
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

Modules, one job each, everything public imported here (``from cosim.record import record``):

- `cosim.record.demand`: `SlotSpec`, `SLOTS`, `slot_spec`, `demand_xml`, `bottleneck_speed`;
- the drivers' settings, `VehicleMix` and `LateralSpeedLimiter`, live in `cosim.sim.drivers` (the SUMO-driven
  traffic provider uses them too);
- `cosim.record.recorder`: `record`, `Recording`, `TrackingNoise` and the NGSIM conversions;
- `cosim.record.files`: `write_recording`, `verified_sha256`, `sidecar_of`, `check_output_dir`, ...;
- `cosim.record.cache`: `cache_dir`, `default_slot_path`.

A test that replaces a name (``monkeypatch.setattr``) patches it where it is used: `default_slot_path`
calls ``cosim.record.cache.record``.
"""

from cosim.record.cache import CACHE_ENV, DEFAULT_MINUTES, cache_dir, default_slot_path
from cosim.record.demand import SLOTS, SlotSpec, bottleneck_speed, demand_xml, slot_spec
from cosim.record.files import (
    SidecarMismatch,
    check_output_dir,
    file_sha256,
    sidecar_of,
    slot_file_names,
    verified_sha256,
    write_recording,
)
from cosim.record.recorder import (
    DEFAULT_SEED,
    FT,
    GLOBAL_ORIGIN_FT,
    HALTING_SPEED,
    NO_HEADWAY_S,
    Recording,
    TrackingNoise,
    record,
)

__all__ = [
    "CACHE_ENV",
    "DEFAULT_MINUTES",
    "DEFAULT_SEED",
    "FT",
    "GLOBAL_ORIGIN_FT",
    "HALTING_SPEED",
    "NO_HEADWAY_S",
    "SLOTS",
    "Recording",
    "SidecarMismatch",
    "SlotSpec",
    "TrackingNoise",
    "bottleneck_speed",
    "cache_dir",
    "check_output_dir",
    "default_slot_path",
    "demand_xml",
    "file_sha256",
    "record",
    "sidecar_of",
    "slot_file_names",
    "slot_spec",
    "verified_sha256",
    "write_recording",
]
