"""Learned traffic in the episode key: canonical 'METHOD@REF#HASH' specs (issue 10 item 1)."""

from __future__ import annotations

import shutil

import pytest

from cosim.errors import InputError
from cosim.runtime.controller_factory import build_traffic_controller
from cosim.runtime.specs import validate_traffic
from ppuu import checkpoints
from ppuu.models.policy import ASSETS


def _hash(stem: str) -> str:
    return str(checkpoints.read_meta(ASSETS / f"{stem}.json")["weights_sha256"])[:12]


def test_every_spelling_of_a_shipped_policy_has_one_canonical_form():
    h1 = _hash("cfm-km-pl-cpu-s1")
    canon = f"cfm-km-pl@cfm-km-pl-cpu-s1#{h1}"
    for text in ("cfm-km-pl", "cfm-km-pl@cfm-km-pl-cpu-s1", canon,
                 f"cfm-km-pl@{ASSETS}/cfm-km-pl-cpu-s1.safetensors",
                 f"cfm-km-pl@{ASSETS}/cfm-km-pl-cpu-s1.json"):
        assert validate_traffic(text) == canon, text
    # Shares and other providers are kept as given; the seed is part of the name.
    h2 = _hash("cfm-pl-cpu-s2")
    got = validate_traffic(" replay:0.5, cfm-pl@cfm-pl-cpu-s2:0.5 ,idm:0")
    assert got == f"replay:0.5,cfm-pl@cfm-pl-cpu-s2#{h2}:0.5,idm:0"
    assert validate_traffic(got) == got  # idempotent: a key's traffic validates to itself


def test_stale_or_wrong_checkpoint_is_one_line():
    with pytest.raises(InputError, match="retrained or replaced") as exc:
        validate_traffic("cfm-km-pl@cfm-km-pl-cpu-s1#000000000000")
    assert "\n" not in str(exc.value)
    with pytest.raises(InputError, match="a cfm-pl policy, not cfm-km-pl"):
        validate_traffic("cfm-km-pl@cfm-pl-cpu-s1")
    with pytest.raises(InputError, match="no such checkpoint"):
        validate_traffic("cfm-km-pl@cfm-km-pl-cpu-s9")


def test_provider_resolves_the_canonical_form_to_the_same_checkpoint(world):
    for seed in (1, 3):
        canon = validate_traffic(f"cfm-km-pl@cfm-km-pl-cpu-s{seed}")
        ctl = build_traffic_controller(canon, world)
        assert ctl.checkpoint.resolve() == (ASSETS / f"cfm-km-pl-cpu-s{seed}.safetensors").resolve()
    with pytest.raises(InputError, match="retrained or replaced"):
        build_traffic_controller("cfm-km-pl@cfm-km-pl-cpu-s1#000000000000", world)


def test_a_retrained_checkpoint_at_the_same_path_gets_a_new_key_and_the_old_key_is_refused(world, tmp_path):
    path = tmp_path / "mine"
    for suffix in (".safetensors", ".json"):
        shutil.copy(ASSETS / f"cfm-km-pl-cpu-s2{suffix}", path.with_suffix(suffix))
    old = validate_traffic(f"cfm-km-pl@{path}")
    assert old == f"cfm-km-pl@{path}#{_hash('cfm-km-pl-cpu-s2')}"
    for suffix in (".safetensors", ".json"):  # "retrained": other weights at the same path
        shutil.copy(ASSETS / f"cfm-km-pl-cpu-s3{suffix}", path.with_suffix(suffix))
    new = validate_traffic(f"cfm-km-pl@{path}")
    assert new == f"cfm-km-pl@{path}#{_hash('cfm-km-pl-cpu-s3')}" != old
    with pytest.raises(InputError, match="retrained or replaced"):
        validate_traffic(old)
    with pytest.raises(InputError, match="retrained or replaced"):
        build_traffic_controller(old, world)
    assert build_traffic_controller(new, world).checkpoint == path.with_suffix(".safetensors")


def test_a_mix_has_one_canonical_order_so_its_items_order_changes_no_driver():
    from cosim.sim.traffic.base import TrafficMix

    h1 = _hash("cfm-km-pl-cpu-s1")
    want = f"replay:0.2,sumo:0.2,cfm-km-pl@cfm-km-pl-cpu-s1#{h1}:0.6"
    spellings = ("replay:0.2,sumo:0.2,cfm-km-pl:0.6", "cfm-km-pl:0.6,sumo:0.2,replay:0.2",
                 "sumo:0.2,cfm-km-pl:0.6,replay:0.2")
    assert {validate_traffic(t) for t in spellings} == {want}
    ids = list(range(1, 400))
    drivers = {tuple(TrafficMix.parse(t, seed=3).assign(ids).values()) for t in spellings}
    assert len(drivers) == 1
    # The order matters to the assignment (which is why it is fixed): the shares' cut points move.
    mix = TrafficMix.parse("replay:0.5,sumo:0.5", seed=3)
    flipped = TrafficMix((("sumo", 0.5), ("replay", 0.5)), seed=3)
    assert mix.assign(ids) != flipped.assign(ids)
    assert TrafficMix.parse("idm:1,replay:1,sumo:1").names == ("replay", "sumo", "idm")
