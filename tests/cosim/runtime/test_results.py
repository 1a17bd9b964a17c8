"""Episode keys and records (cosim/runtime/results.py): one definition of the key, data identity, robust
reading."""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import pytest

from cosim.runtime.results import (
    KEY_FIELDS,
    EpisodeKey,
    EpisodeResult,
    append_result,
    completed_ids,
    read_results,
)

REPO = Path(__file__).resolve().parents[3]
KEY = EpisodeKey("0500-0515", 31, "idm", "replay", 0, 120, data_hash="a" * 16, net_hash="b" * 16)
OUTCOME = dict(outcome="success", success=True, collision="", collision_with="", off_road=False, steps=100,
               time_s=10.0, distance_m=150.0, mean_speed=15.0, cost_proximity=0.1, cost_lane=0.2,
               cost_offroad=0.0, ms_per_step=3.0, ms_controller=0.5, sumo_collisions=0, final_x=200.0)


def _other_value(f: dataclasses.Field, value):
    if f.name == "vehicle_id":
        return value + 1
    if f.name in ("seed", "start_frame", "max_steps"):
        return (value or 0) + 7
    return str(value) + "x"


@pytest.mark.parametrize("name", KEY_FIELDS)
def test_every_key_field_is_in_the_id_and_in_the_record(name):
    f = next(f for f in dataclasses.fields(EpisodeKey) if f.name == name)
    other = dataclasses.replace(KEY, **{name: _other_value(f, getattr(KEY, name))})
    assert other.id() != KEY.id()
    record = EpisodeResult.from_key(other, **OUTCOME)
    assert getattr(record, name) == getattr(other, name)
    assert name in json.loads(record.to_json())
    assert record.key() == other and record.key_id() == other.id()


def test_the_record_derives_its_key_fields_from_the_key():
    names = [f.name for f in dataclasses.fields(EpisodeResult)]
    assert tuple(names[: len(KEY_FIELDS)]) == KEY_FIELDS
    assert isinstance(EpisodeResult.from_key(KEY, **OUTCOME), EpisodeKey)


def test_keys_of_different_data_or_nets_never_match():
    # Issue 11 item 2: resume used to reuse a result of other trajectories (the key had no data field).
    a = KEY
    b = dataclasses.replace(KEY, data_hash="c" * 16)
    n = dataclasses.replace(KEY, net_hash="d" * 16)
    assert len({a.id(), b.id(), n.id()}) == 3


def test_from_key_resolves_the_start_frame_and_refuses_key_fields():
    key = dataclasses.replace(KEY, start_frame=None)
    r = EpisodeResult.from_key(key, start_frame=42, **OUTCOME)
    assert r.start_frame == 42 and r.code_version and r.data_hash == KEY.data_hash
    assert EpisodeResult.from_key(KEY, start_frame=120, **OUTCOME).start_frame == 120
    with pytest.raises(ValueError, match="contradicts"):
        EpisodeResult.from_key(KEY, start_frame=5, **OUTCOME)
    with pytest.raises(TypeError, match="slot"):
        EpisodeResult.from_key(KEY, slot="0400-0415", **OUTCOME)
    with pytest.raises(TypeError):
        EpisodeResult.from_key(KEY, outcome="success")  # measurements missing
    with pytest.raises(ValueError, match="outcome must be one of"):
        EpisodeResult.from_key(KEY, **{**OUTCOME, "outcome": "crashed"})


def test_failed_record_has_zeros_and_the_error():
    r = EpisodeResult.failed(dataclasses.replace(KEY, start_frame=None), "ValueError: no such vehicle")
    assert r.outcome == "error" and r.error.startswith("ValueError") and r.start_frame == 0
    assert r.steps == 0 and r.distance_m == 0.0 and r.success is False and r.data_hash == KEY.data_hash


def test_json_round_trip(tmp_path):
    r = EpisodeResult.from_key(KEY, **OUTCOME)
    assert EpisodeResult.from_dict(json.loads(r.to_json())) == r
    out = tmp_path / "r.jsonl"
    append_result(out, r)
    assert read_results(out) == [r] and completed_ids(out) == {KEY.id()}


def test_old_records_load_and_never_match_a_key_with_data_identity():
    old = read_results(REPO / "docs" / "data" / "crash-table.jsonl")
    assert len(old) > 500
    first = old[0]
    assert first.data_hash == "" and first.net_hash == ""
    new = dataclasses.replace(first.key(), data_hash="a" * 16, net_hash="b" * 16)
    assert new.id() not in {r.key_id() for r in old}


def test_a_record_written_before_options_and_sumo_existed_loads():
    d = json.loads(EpisodeResult.from_key(KEY, **OUTCOME).to_json())
    for name in ("options", "sumo", "data_hash", "net_hash"):
        del d[name]
    r = EpisodeResult.from_dict({**d, "some_future_field": 1})
    assert r.options == r.sumo == r.data_hash == ""


def test_invalid_utf8_in_the_last_line_is_a_torn_line(tmp_path):
    # Issue 11 item 8: one bad byte in the last line made the whole file unusable (UnicodeDecodeError).
    out = tmp_path / "r.jsonl"
    r = EpisodeResult.from_key(KEY, **OUTCOME)
    append_result(out, r)
    with open(out, "ab") as fh:
        fh.write(b'{"slot": "0500-\xff\xfe')
    assert read_results(out) == [r]
    # Appending after it starts a new line, and both good records read back.
    r2 = EpisodeResult.from_key(dataclasses.replace(KEY, vehicle_id=32), **OUTCOME)
    append_result(out, r2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a torn line is expected after a kill: no noise about it
        assert read_results(out) == [r, r2]


@pytest.mark.parametrize("garbage,warns", [
    (b"\x00\x01\x02", False), (b"\xc3(", False), (b'{"slot": "05', False),  # torn or garbled: silent
    (b"[1, 2]", True), (b'{"slot": 3}', True), (b'"text"', True),  # JSON but not a record: a warning
])
def test_garbage_lines_are_skipped(tmp_path, garbage, warns):
    out = tmp_path / "r.jsonl"
    r = EpisodeResult.from_key(KEY, **OUTCOME)
    out.write_bytes(garbage + b"\n" + r.to_json().encode() + b"\n" + garbage)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert read_results(out) == [r]
    assert len(caught) == (2 if warns else 0)
    assert all(":1: not a result record" in str(w.message) or ":3: not" in str(w.message) for w in caught)


def test_the_world_tells_data_sets_and_nets_apart(tmp_path):
    # Issue 11 item 2, end to end: data B is data A with one vehicle moved sideways; their keys differ.
    import hashlib

    from cosim.errors import InputError
    from cosim.runtime.world import World
    from cosim.sim.network import DEFAULT_NET, HOV_NET

    slot_file = "trajectories-0500-0515.txt"
    text = "".join(
        f"{v} {f} 30 {1113436800000 + 100 * f} {6.0 + 12 * v:.3f} {10.0 + 3 * f:.3f} 0 0 15 6 2 30 0 {v + 1} "
        "0 0 0 9999.99\n" for v in (1, 2) for f in range(1, 31))
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / slot_file).write_text(text)
    (tmp_path / "b" / slot_file).write_text(text.replace(" 18.000 ", " 19.500 "))
    a, b = World(tmp_path / "a"), World(tmp_path / "b")
    ida, idb = a.identity("0500-0515"), b.identity("0500-0515")
    assert ida["data_hash"] == hashlib.sha256(text.encode()).hexdigest()[:16]
    assert ida["data_hash"] != idb["data_hash"] and ida["net_hash"] == idb["net_hash"]
    assert ida["net_hash"] == hashlib.sha256(DEFAULT_NET.read_bytes()).hexdigest()[:16]
    hov = World(tmp_path / "a", net_file=HOV_NET).identity("0500-0515")
    assert hov["net_hash"] != ida["net_hash"]
    key_a = EpisodeKey("0500-0515", 1, "idm", "replay", 0, 1, **ida)
    key_b = dataclasses.replace(key_a, **idb)
    assert key_a.id() != key_b.id()
    a.check_key(key_a)
    with pytest.raises(InputError, match="data_hash"):
        a.check_key(key_b)
    with pytest.raises(InputError, match="data_hash '' is not the world's"):
        a.check_key(dataclasses.replace(key_a, data_hash=""))
    # A log built in code gets a hash of its contents: two different logs never share keys.
    a.add_log("scenario", a.log("0500-0515"))
    b.add_log("scenario", b.log("0500-0515"))
    assert a.identity("scenario")["data_hash"] != b.identity("scenario")["data_hash"]
    a.add_log("named", a.log("0500-0515"), sha256="f" * 64)
    assert a.identity("named")["data_hash"] == "f" * 16


def _legacy(key: EpisodeKey, **outcome) -> EpisodeResult:
    """A record as written before max_steps was in the key: its JSON without the field, read back."""
    d = json.loads(EpisodeResult.from_key(key, **{**OUTCOME, **outcome}).to_json())
    del d["max_steps"]
    return EpisodeResult.from_dict(d)


def test_the_step_cap_is_in_the_key():
    # Review: resume reused a record run with another --max-steps (the cap was not in the key).
    a = dataclasses.replace(KEY, max_steps=50)
    b = dataclasses.replace(KEY, max_steps=60)
    assert a.id() != b.id() and "max_steps" in KEY_FIELDS
    assert EpisodeResult.from_key(a, **OUTCOME).max_steps == 50


def test_an_old_record_reads_as_its_cap_where_it_shows_it():
    key = dataclasses.replace(KEY, max_steps=None)
    timed_out = _legacy(key, outcome="timeout", success=False, steps=60)
    assert timed_out.max_steps == 60  # a timeout stops at the cap
    assert _legacy(key).max_steps is None  # ended at step 100 under some cap >= 100: unknown


def test_with_caps_finds_an_old_record_under_every_cap_it_fits():
    from cosim.runtime.results import with_caps

    old = _legacy(dataclasses.replace(KEY, max_steps=None))  # a success at step 100
    records = {old.key_id(): old}
    k1500, k100, k99 = (dataclasses.replace(KEY, max_steps=n) for n in (1500, 100, 99))
    found = with_caps(records, [k1500, k100, k99])
    assert found[k1500.id()] == dataclasses.replace(old, max_steps=1500)
    assert found[k1500.id()].key_id() == k1500.id() and k100.id() in found
    assert k99.id() not in found  # it ran past 99 steps: not what a run capped at 99 gives
    # A timeout fits only its own cap, and a record of the key's own cap wins over an old one.
    tout = _legacy(dataclasses.replace(KEY, max_steps=None), outcome="timeout", success=False, steps=60)
    assert set(with_caps({tout.key_id(): tout}, [k1500, dataclasses.replace(KEY, max_steps=60)])) == {
        tout.key_id()}
    own = EpisodeResult.from_key(k1500, **{**OUTCOME, "steps": 7})
    assert with_caps({**records, own.key_id(): own}, [k1500])[k1500.id()] is own


def test_committed_records_all_load_with_a_cap_only_where_they_show_it():
    for path in sorted((REPO / "docs" / "data").rglob("*.jsonl")):
        if path.parent.name == "campaign":
            continue  # the training ledger (cosim/cli/campaign.py), not episode records
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
        try:
            records = read_results(path)
        except TypeError:
            continue  # not an episode-record file (e.g. scenario outputs)
        if not records:
            continue
        assert len(records) == len(lines), path
        for line, r in zip(lines, records, strict=True):
            raw = json.loads(line)
            if "max_steps" in raw:  # written with the cap in the key: it is what the record says
                assert r.max_steps == raw["max_steps"], path
                assert r.outcome != "timeout" or r.steps == r.max_steps, (path, line)
            else:  # older: a cap only where the record shows one (a timeout stops at it)
                assert r.max_steps == (r.steps if r.outcome == "timeout" else None), path


@pytest.mark.parametrize("kind", ["fifo", "device"])
def test_results_files_that_are_not_regular_files_are_never_read_or_appended_to(tmp_path, kind):
    # Issue 16 item 1: /dev/full as --out was read without end (21.6 GB); a FIFO hung forever.
    import os

    from cosim.errors import InputError

    if kind == "fifo":
        path = tmp_path / "r.jsonl"
        os.mkfifo(path)
    else:
        path = Path("/dev/full")
    with pytest.raises(InputError, match="not a regular file"):
        read_results(path)
    with pytest.raises(OSError):  # at once: 'not a regular file', or ENXIO for a FIFO nobody reads
        append_result(path, EpisodeResult.from_key(KEY, **OUTCOME))


def test_results_lock_is_exclusive_across_open_files(tmp_path):
    import fcntl

    from cosim.runtime.results import results_lock

    out = tmp_path / "r.jsonl"
    with results_lock(out):
        with open(out, "a") as other, pytest.raises(BlockingIOError):
            fcntl.flock(other.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    with open(out, "a") as other:
        fcntl.flock(other.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # released with the block
    assert out.read_bytes() == b""  # the lock writes nothing


def test_a_record_that_cannot_be_written_is_kept_and_named(tmp_path, full_disk):
    import cosim.runtime.results as results

    out = full_disk
    r = EpisodeResult.from_key(KEY, **OUTCOME)
    with pytest.raises(results.ResultsWriteError, match="No space left on device") as exc:
        results.save_result(out, r)
    (spare,) = (tmp_path / "spare").iterdir()
    assert read_results(spare) == [r] and str(spare) in str(exc.value) and "\n" not in str(exc.value)
