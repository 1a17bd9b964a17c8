"""The evaluation protocols (cosim.runtime.protocols): constants, collision tests, keys, and episodes under
each."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import InputError
from cosim.runtime import collision, protocols
from cosim.runtime.controller_factory import build_controller
from cosim.runtime.episode import SUCCESS_X, Episode, EpisodeConfig
from cosim.runtime.results import EpisodeKey, EpisodeResult
from ppuu.observation import CONTEXT

SLOT = "0500-0515"  # the `slot_dir` fixture's slot
L, W = 4.6, 1.8


def test_constants_are_the_reference_numbers_in_metres():
    # ppuu-reference.md §1-§2: SCALE 24 px / 3.7 m, X_OFFSET 470 px, look_ahead 130 km/h * 1 s,
    # screen 2040 px; valid from back_x > look_ahead, success at x > screen_w - 1.75 look_ahead.
    assert protocols.PX_PER_M == pytest.approx(6.486, abs=1e-3)
    assert protocols.LOOK_AHEAD * protocols.PX_PER_M == pytest.approx(234.2, abs=0.1)
    assert protocols.VALID_REAR_X == pytest.approx(108.6, abs=0.05)
    assert protocols.SUCCESS_REAR_X == pytest.approx(323.8, abs=0.05)
    screen_px = (protocols.SUCCESS_REAR_X - protocols.SCREEN_X0) * protocols.PX_PER_M
    assert screen_px == pytest.approx(1630.1, abs=0.05)


def _ahead_at(penetration: float, dy: float = 0.0):
    """Another car of the ego's size straight ahead, its rear `penetration` m inside the ego's front."""
    centre = np.array([[L - penetration, dy]])
    return centre, np.array([[1.0, 0.0]]), np.array([L]), np.array([W])


@pytest.mark.parametrize("speed", [0.0, 10.0])
def test_pixel_collision_ignores_a_sliver_and_counts_half_a_metre(speed):
    ego = (np.zeros(2), np.array([1.0, 0.0]), L, W)
    for pen, want in [(0.1, False), (0.3, False), (0.6, True), (1.0, True)]:
        other = _ahead_at(pen)
        assert collision.overlaps(*ego, *other)[0]  # strict: any overlap is a crash
        assert collision.pixel_collisions(*ego, speed, *other)[0] == want, (pen, speed)
    # Sideways: a car beside, reaching `pen` m across the ego's side.
    for pen, want in [(0.1, False), (0.6, True)]:
        other = (np.array([[0.0, W - pen]]), np.array([[1.0, 0.0]]), np.array([L]), np.array([W]))
        assert collision.overlaps(*ego, *other)[0]
        assert collision.pixel_collisions(*ego, speed, *other)[0] == want, (pen, speed)


def test_ahead_collision_needs_a_metre_on_both_axes_and_a_car_ahead():
    rear = np.zeros(2)

    def hit(dx, dy):
        return collision.ahead_collisions(rear, L, W, np.array([[dx, dy]]), np.array([L]), np.array([W]))[0]

    assert hit(L - 1.2, 0.0)          # 1.2 m into the ego from ahead
    assert not hit(L - 0.8, 0.0)      # 0.8 m: not enough
    assert not hit(-(L - 1.2), 0.0)   # the same overlap from behind is not 'ahead'
    assert not hit(L - 1.2, W - 0.8)  # 0.8 m across
    assert hit(L - 1.2, W - 1.2)


def test_keys_and_records_carry_the_protocol_and_strict_ids_are_unchanged():
    k = EpisodeKey(SLOT, 7, "idm", start_frame=3, max_steps=1500)
    assert k.protocol == "strict"
    assert k.id() == "0500-0515/7/idm/replay/0/3///////1500"  # the format of the committed records
    p = EpisodeKey(SLOT, 7, "idm", start_frame=3, max_steps=None, protocol="ppuu")
    assert p.id() == "0500-0515/7/idm/replay/0/3///////None/ppuu"
    assert EpisodeKey(SLOT, 7, "idm", start_frame=3, max_steps=None, protocol="v").id() != p.id()
    r = EpisodeResult.failed(p, "x")
    back = EpisodeResult.from_dict(json.loads(r.to_json()))
    assert back.protocol == "ppuu" and back.key_id() == p.id()
    old = json.loads(EpisodeResult.failed(k, "x").to_json())
    del old["protocol"], old["success_alt"]  # a record written before the fields
    back = EpisodeResult.from_dict(old)
    assert back.protocol == "strict" and back.key_id() == k.id() and back.success_alt_of == back.success
    # A committed record's id is the '/'-join of its key fields as they were before the protocol.
    records = Path(__file__).resolve().parents[3] / "docs/data/table1/records.jsonl"
    d = json.loads(records.read_text().splitlines()[0])
    rec = EpisodeResult.from_dict(d)
    before = [f.name for f in fields(EpisodeKey) if f.name != "protocol"]
    assert rec.key_id() == "/".join(str(d.get(n)) for n in before)


def test_protocol_specs_are_checked():
    from cosim.runtime import specs

    assert specs.validate_protocols("strict,ppuu,v", many=True) == ["strict", "ppuu", "v"]
    with pytest.raises(InputError, match="unknown protocol"):
        specs.validate_protocols("paper")
    with pytest.raises(InputError, match="one protocol"):
        specs.validate_protocols("strict,v")
    assert specs.check_max_steps(None, ["strict", "ppuu", "v"]) == {"strict": 1500, "ppuu": None, "v": None}
    assert specs.check_max_steps(300, ["v"]) == {"v": 300}


@pytest.mark.parametrize("protocol", protocols.PROTOCOLS)
def test_expert_succeeds_where_the_protocol_says(world, protocol):
    """The log-replaying expert succeeds under every protocol; its take-over and its success are at the
    protocol's frames: strict from the 20th logged frame to the front at SUCCESS_X, the reference
    protocols from 20 frames after the rear passes 108.6 m to the rear at 323.8 m."""
    vid = world.pick_vehicles(SLOT, 3)[1]
    track = world.log(SLOT).track(vid)
    key = EpisodeKey(SLOT, int(vid), "expert", start_frame=int(track.frames[0]),
                     max_steps=protocols.default_max_steps(protocol), protocol=protocol,
                     **world.identity(SLOT))
    config = EpisodeConfig(max_steps=key.max_steps)
    ep = Episode(world, key, build_controller(key, world), config)
    r = ep.run()
    assert r.outcome == "success" and r.success and r.success_alt, r
    assert r.protocol == protocol and r.key_id() == key.id()
    assert json.loads(r.to_json())["protocol"] == protocol
    if protocol == "strict":
        takeover = CONTEXT
        end = int(np.argmax(track.front[:, 0] >= SUCCESS_X))
    else:
        first_valid = int(np.argmax(track.rear[:, 0] > protocols.VALID_REAR_X))
        takeover = first_valid + CONTEXT
        end = int(np.argmax(track.rear[:, 0] > protocols.SUCCESS_REAR_X))
        assert r.max_steps is None  # no cap: the log's end only
        assert takeover > CONTEXT  # the bundled egos enter well before 108.6 m
    assert ep.takeover_step == takeover
    assert abs(r.steps - (end - takeover + 1)) <= 1, (r.steps, end, takeover)
    want = track.front[end, 0] - track.front[takeover - 1, 0]
    assert r.distance_m == pytest.approx(want, abs=0.5 + 0.1 * float(track.speed[end]))
    if protocol != "strict":
        assert 150 < r.distance_m < 216  # ~175-215 m controlled (ref. §2), against ~420 m strict
