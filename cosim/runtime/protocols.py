"""Evaluation protocols of the replay test: ours ('strict') and the reference code's ('ppuu', 'v').

Every episode key and record names its protocol (`EpisodeKey.protocol`, DESIGN.md §7a).  The numbers
below are the reference implementations' (reference/ppuu-reference.md §2 "Controlled car and episodes",
§4 "PPUU proximity cost", §7), converted from its screen pixels to our world frame (x along the road
from the study-area entry [m]; the kinematic state's reference point is the rear centre, as PPUU's car
position is its rear; §1 "Per-car trajectory conversion").

strict (ours, the default; the records in docs/data were made with it)
    take-over after the vehicle's first CONTEXT (20) logged frames, at its entry; success when the front
    passes `cosim.runtime.episode.SUCCESS_X` (466.9 m, ~420 m controlled); a crash is any overlap of the
    oriented boxes in any direction and ends the episode; off-road when any footprint corner leaves the
    drivable area; a timeout after `max_steps` (1500 steps, 150 s) or the log's end.

ppuu (the original PPUU evaluator, Atcold/pytorch-PPUU, "A" in the reference)
    take-over 20 frames after the rear first passes `VALID_REAR_X` (108.6 m: the first of the 20 "valid"
    frames is the context's oldest; §1 "valid", §2 `is_autonomous`); success when the rear passes
    `SUCCESS_REAR_X` (323.8 m; §2 `arrived_to_dst`), so ~175-215 m are driven under control; collision =
    the pixel proximity cost > 0.99 (§2 A `count_collisions`), whose mask is 1 over the footprint shrunk
    by alpha = 1 m in length and width (§4), i.e. another car reaching ~0.5 m into the ego
    (`cosim.runtime.collision.pixel_collisions`); it ends the episode; off-road when the reference point (rear
    centre) leaves the drivable area (§2 "Off-road / off-screen": the car's y outside the lanes and the
    ramp); no step cap: the log's end is the only limit (§2 "Done").

v (the paper author's fork, vladisai/pytorch-PPUU, "V"; its newer evaluator)
    as 'ppuu' (take-over, success line, pixel collision, off-road, the log's end), but an episode ends on
    a collision only when the pixel collision and the geometric *ahead* collision hold together (a
    neighbour ahead overlapping by more than `AHEAD_OVERLAP` = 1 m along x and across y, §2 V
    `count_collisions`, `unfold`).  Pixel collisions behind or beside do not end it.  Two success rates
    (§7 `get_performance_stats`): `success` = arrived with no pixel collision at any step (V's
    `success_rate`; the record's outcome is then 'collision' for any episode with a pixel collision, as
    V's `collision_rate` counts it), and `success_alt` = arrived with no ahead collision (V's
    `success_rate_alt`).

Under 'strict' and 'ppuu' the first collision ends the episode, so `success_alt` = `success` there.
"""

from __future__ import annotations

from cosim.errors import InputError

PROTOCOLS = ("strict", "ppuu", "v")
"""Names of the protocols; 'strict' is the default (and that of every record written before the field)."""

DEFAULT_PROTOCOL = "strict"

PX_PER_M = 24 / 3.7
"""The reference simulator's screen scale [px/m]: a lane of 24 px is 3.7 m (SCALE = 6.486, ref. §1)."""
SCREEN_X0 = 470 / PX_PER_M
"""World x [m] of screen x = 0: the reference shifts Local Y by X_OFFSET = 470 px (ref. §1), 72.5 m."""
LOOK_AHEAD = 130 / 3.6
"""The reference's look_ahead, MAX_SPEED 130 km/h times 1 s [m] (234.2 px = 36.1 m; ref. §2)."""
SCREEN_W = 2040 / PX_PER_M
"""Width of the reference's screen, 85 lane widths = 2040 px [m] (314.5 m; ref. §2 "Geometry")."""

VALID_REAR_X = SCREEN_X0 + LOOK_AHEAD
"""A frame is 'valid' (stored, and counted towards the 20 context frames before the take-over) once the
rear passes screen x = look_ahead (ref. §1 "valid": back_x > look_ahead) = 108.6 m."""
SUCCESS_REAR_X = SCREEN_X0 + SCREEN_W - 1.75 * LOOK_AHEAD
"""Success (`arrived_to_dst`) when the rear passes screen x = screen_w - 1.75 look_ahead (1630 px; ref. §2)
= 323.8 m."""
PIXEL_ALPHA = 1.0
"""The footprint in the proximity mask is shrunk by alpha = 1 m in length and in width (ref. §4
"PPUU proximity cost": max_x from L - alpha, max_y from W - alpha): 0.5 m on every side."""
PIXEL_THRESHOLD = 0.99
"""A pixel collision is a pixel proximity cost > 0.99 (ref. §2 A `count_collisions`)."""
SAFE_TIME, SAFE_MARGIN = 1.5, 1.0
"""The mask falls from 1 to 0 over the safe distance 1.5 s * v + 1 m ahead and behind (ref. §4); above
the threshold it reaches (1 - 0.99) of that beyond the shrunk footprint."""
AHEAD_OVERLAP = 1.0
"""V's geometric collision: longitudinal overlap > 1 m and |dy| + 1 m < (w1 + w2) / 2 (ref. §2 V
`count_collisions`) [m]."""


def check_protocol(name: str, flag: str = "--protocol") -> str:
    """The protocol `name`, or InputError naming the choices."""
    if name not in PROTOCOLS:
        raise InputError(f"{flag} {name!r}: unknown protocol (expected one of {', '.join(PROTOCOLS)})")
    return name


def parse_protocols(text: str, flag: str = "--protocol") -> list[str]:
    """A comma list of protocols, each checked, duplicates dropped (order kept)."""
    names = [p.strip() for p in str(text).split(",") if p.strip()]
    if not names:
        raise InputError(f"{flag} {text!r}: no protocol named (expected {', '.join(PROTOCOLS)})")
    return list(dict.fromkeys(check_protocol(p, flag) for p in names))


def reference_protocol(name: str) -> bool:
    """Whether `name` is one of the reference code's protocols ('ppuu', 'v')."""
    return check_protocol(name, "protocol") != "strict"


def default_max_steps(protocol: str, strict_cap: int = 1500) -> int | None:
    """The step cap a protocol runs with when none is given: strict's 150 s, none (the log's end) for the
    reference protocols."""
    return strict_cap if not reference_protocol(protocol) else None


def takeover_index(rear_x, first: int = 0) -> int | None:
    """Index (into a track's frames, from `first`) of the first 'valid' frame of a reference protocol:
    the rear x (T,) [m] first beyond VALID_REAR_X; None if it never gets there."""
    import numpy as np

    x = np.asarray(rear_x, dtype=float)[first:]
    hit = np.flatnonzero(x > VALID_REAR_X)
    return first + int(hit[0]) if len(hit) else None
