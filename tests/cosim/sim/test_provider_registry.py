"""Traffic providers are registered once (`cosim.sim.traffic.base.PROVIDERS`): a new provider is its module
and one registration line, and then parses, keys and drives episodes like the built-in ones."""

from __future__ import annotations

from pathlib import Path

import pytest

from cosim.errors import InputError
from cosim.runtime.controller_factory import build_controller
from cosim.runtime.episode import Episode, EpisodeConfig
from cosim.runtime.results import EpisodeKey
from cosim.sim.traffic import base
from cosim.sim.traffic.replay import ReplayProvider
from cosim.sim.traffic.sumo_driven import SumoProvider

PLUGINS = Path(__file__).resolve().parents[2] / "plugins"
SLOT = "0500-0515"  # the slot of the `slot_dir` fixture (tests/conftest.py)


def test_the_built_in_providers_are_the_registered_classes():
    assert base.provider_class("replay") is ReplayProvider
    assert base.provider_class("sumo") is SumoProvider
    mix = base.TrafficMix.parse("idm:1,sumo:1,replay:1")
    assert [n for n, _ in mix.fractions] == ["replay", "sumo", "idm"]


def test_an_unregistered_provider_is_refused_by_name():
    with pytest.raises(InputError, match="unknown traffic 'frozen' .expected replay, sumo or a controller"):
        base.TrafficMix.parse("frozen:0.5,replay:0.5")


def test_one_registration_line_makes_a_provider_drive_episodes(world, monkeypatch):
    monkeypatch.syspath_prepend(str(PLUGINS))
    monkeypatch.setitem(base.PROVIDERS, "frozen", "frozen_traffic:FrozenProvider")
    mix = base.TrafficMix.parse("frozen:0.5,replay:0.5")
    assert [n for n, _ in mix.fractions] == ["replay", "frozen"]  # registration order, then controllers

    vid = world.pick_vehicles(SLOT, 1)[0]
    start = int(world.log(SLOT).track(vid).frames[0])

    def run(traffic):
        key = EpisodeKey(SLOT, int(vid), "idm", traffic, 0, start)
        return Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=60)).run()

    frozen, replay = run("replay:0.5,frozen:0.5"), run("replay")
    # Half the cars are driven by the new provider, which replays the log as replay does: the same episode.
    assert "frozen=" in frozen.vehicles and frozen.vehicles != replay.vehicles
    assert (frozen.outcome, frozen.steps, frozen.final_x) == (replay.outcome, replay.steps, replay.final_x)
