"""Typed specs parsed once (`cosim.runtime.specs.ControllerSpec`, `TrafficSpec`) and the one function that
makes an episode key from them (`cosim.runtime.keys.episode_key`)."""

from __future__ import annotations

import re
from pathlib import Path

from cosim.runtime import specs
from cosim.runtime.keys import episode_key
from cosim.runtime.results import EpisodeKey
from ppuu.checkpoint_ref import resolve

ROOT = Path(__file__).resolve().parents[3]


class _World:
    """The data identity is the world's; a stand-in with fixed hashes is enough for the keys."""

    def identity(self, slot: str) -> dict[str, str]:
        return {"data_hash": f"data-of-{slot}", "net_hash": "the-net"}


def test_the_key_holds_what_the_specs_resolved():
    ego = specs.validate_controller("dfm-km-mpc", "horizon=10", "constant-velocity")
    traffic = specs.parse_traffic("idm:0.5,cfm-km-pl:0.5")
    key = episode_key(_World(), "0500-0515", 7, 30, ego, traffic, seed=3, sumo="sublane_resolution=0.8",
                      protocol="ppuu", max_steps=40)
    ref = resolve("policy", "cfm-km-pl-cpu-s1")
    mix = f"cfm-km-pl@cfm-km-pl-cpu-s1#{ref.name_hash}:0.5,idm:0.5"
    assert key == EpisodeKey("0500-0515", 7, "dfm-km-mpc", mix, 3, 30, checkpoint="",
                             predictor="constant-velocity", options="horizon=10",
                             sumo="sublane_resolution=0.8", data_hash="data-of-0500-0515", net_hash="the-net",
                             max_steps=40, protocol="ppuu")
    policy = specs.validate_controller("cfm-pl")
    key = episode_key(_World(), "0400-0415", 1, None, policy)
    assert key.traffic == "replay" and key.start_frame is None and key.max_steps is None
    assert key.checkpoint == resolve("policy", "cfm-pl-cpu-s1").key_hash
    label = episode_key(_World(), "stress", 1, 1, specs.ControllerSpec("expert"),
                        specs.TrafficSpec.label("scenario"))
    assert label.traffic == "scenario" and label.checkpoint == ""


def test_a_traffic_spec_carries_its_items_resolved_in_the_canonical_order():
    spec = specs.parse_traffic(" idm:0.2, cfm-km-pl@cfm-km-pl-cpu-s2:0.3 ,replay:0.5")
    assert [i.name.partition("@")[0] for i in spec.items] == ["replay", "cfm-km-pl", "idm"]
    replay, policy, idm = spec.items
    assert (replay.controller, replay.ref, replay.share) == ("", None, "0.5")
    assert (idm.controller, idm.ref, idm.share) == ("idm", None, "0.2")
    assert policy.controller == "cfm-km-pl" and policy.ref == resolve("policy", "cfm-km-pl-cpu-s2")
    assert policy.name == f"cfm-km-pl@{policy.ref.canonical}" and policy.share == "0.3"
    assert spec.text == str(spec) == specs.validate_traffic(spec.text)  # a key's traffic parses to itself
    assert specs.parse_traffic(spec.text) == spec


KEY_MAKERS = ("cosim/runtime/keys.py", "cosim/runtime/results.py")
"""The only modules that call `EpisodeKey(...)`: the one builder, and a record's key read back."""
FRONT_ENDS = tuple(p for p in sorted((ROOT / "cosim").rglob("*.py"))
                   if str(p.relative_to(ROOT)) not in KEY_MAKERS)
"""Every other module of cosim: the commands, the API, the env, the benchmarks, DAgger rounds, ..."""


def test_front_ends_make_keys_only_through_episode_key():
    """`EpisodeKey(...)` is called by `cosim.runtime.keys.episode_key` (and by `cosim.runtime.results`, a
    record's key back from its fields), not by hand in a front end."""
    for path in FRONT_ENDS:
        assert not re.findall(r"(?<![\w.`])EpisodeKey\(", path.read_text()), path
    assert re.findall(r"(?<![\w.`])EpisodeKey\(", (ROOT / KEY_MAKERS[0]).read_text())
