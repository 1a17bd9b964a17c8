"""Checkpoint identity in episode keys and checkpoint checks before the first episode (issue 16 item 5,
review item a), and the declared option ranges (item 8)."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import pytest
import torch

from cosim.errors import InputError
from cosim.runtime import specs
from cosim.runtime.results import EpisodeKey
from ppuu.models import ASSETS as FM_ASSETS
from ppuu.models.policy import ASSETS as POLICY_ASSETS


def _copy(src: Path, dst: Path) -> Path:
    for suffix in (".safetensors", ".json"):
        shutil.copyfile(src.with_name(src.name + suffix), dst.with_name(dst.name + suffix))
    return dst.with_name(dst.name + ".safetensors")


def _key(spec: specs.ControllerSpec) -> str:
    return EpisodeKey("0500-0515", 1, spec.name, "replay", 0, 10, checkpoint=spec.checkpoint,
                      predictor=spec.predictor, options=spec.options).id()


@pytest.mark.parametrize("name, shipped", [
    ("cfm-km-pl", POLICY_ASSETS / "cfm-km-pl-cpu-s1.safetensors"),
    ("cfm-pl", POLICY_ASSETS / "cfm-pl-cpu-s1.safetensors"),
    ("dfm-km-pl", POLICY_ASSETS / "dfm-km-pl-cpu-s1.safetensors"),
    ("cfm-km-mpc", FM_ASSETS / "cfm-km-cpu.safetensors"),
])
def test_a_default_checkpoint_has_the_identity_of_its_shipped_file(name, shipped):
    """Review item (a): `cfm-km-pl` recorded checkpoint='' while it loaded the shipped weights, so a
    resumed batch reused records of earlier weights.  Now the bare name and name@<its shipped file> are
    one key, and that key names the weights."""
    bare = specs.validate_controller(name)
    explicit = specs.validate_controller(f"{name}@{shipped}")
    assert bare.checkpoint == explicit.checkpoint == specs.file_hash(shipped) != ""
    assert _key(bare) == _key(explicit)
    # The worker gets the same reference either way: it loads the file the key names and checks it.
    assert bare.factory_options() == explicit.factory_options() == (("checkpoint", bare.ref),)
    assert bare.ref.path.resolve() == shipped.resolve() and bare.ref.key_hash == bare.checkpoint


def test_other_weights_give_another_key(tmp_path):
    s1 = specs.validate_controller("cfm-km-pl")
    s2 = specs.validate_controller(f"cfm-km-pl@{POLICY_ASSETS / 'cfm-km-pl-cpu-s2.safetensors'}")
    assert s1.checkpoint != s2.checkpoint and _key(s1) != _key(s2)
    # The same file by its JSON or its weights: one identity.
    copy = _copy(POLICY_ASSETS / "cfm-km-pl-cpu-s2", tmp_path / "mine")
    assert specs.validate_controller(f"cfm-km-pl@{copy.with_suffix('.json')}").checkpoint == s2.checkpoint


def _retrain_in_place(dst: Path, src_stem: str) -> None:
    """Other weights at the same path, written over the old file (same size, same inode: a retrain that
    writes in place, which no stat-keyed cache may mistake for the old weights)."""
    for suffix in (".safetensors", ".json"):
        with open(dst.with_suffix(suffix), "r+b") as fh:
            fh.truncate(0)
            fh.write((POLICY_ASSETS / f"{src_stem}{suffix}").read_bytes())


def test_a_retrained_default_checkpoint_gives_a_new_key_and_the_old_key_is_refused(tmp_path, monkeypatch,
                                                                                     world):
    """The stale-resume bug: `--controller cfm-km-pl` (no path) loads the catalog's shipped default.  Its
    key must name those weights, exactly as the traffic item 'cfm-km-pl' does: after a retrain of the
    default a resumed batch finds no record of the old weights under the new key, and a task made before
    the retrain is not run on the new weights under the old key."""
    from dataclasses import replace

    import ppuu.control.catalog as catalog
    from cosim.runtime.controller_factory import build_controller
    from cosim.runtime.results import EpisodeResult, append_result, completed_ids

    default = _copy(POLICY_ASSETS / "cfm-km-pl-cpu-s2", tmp_path / "cfm-km-pl-default")
    monkeypatch.setitem(catalog.CATALOG, "cfm-km-pl",
                        replace(catalog.CATALOG["cfm-km-pl"], default_checkpoint=lambda: default))
    old = specs.validate_controller("cfm-km-pl")
    assert old.checkpoint == specs.file_hash(POLICY_ASSETS / "cfm-km-pl-cpu-s2.safetensors") != ""
    assert old.ref.path == default
    out = tmp_path / "r.jsonl"
    old_key = EpisodeKey("0500-0515", 1, old.name, "replay", 0, 10, checkpoint=old.checkpoint)
    append_result(out, EpisodeResult.failed(old_key, "stands for a finished record"))

    _retrain_in_place(default, "cfm-km-pl-cpu-s3")
    new = specs.validate_controller("cfm-km-pl")
    assert new.checkpoint == specs.file_hash(POLICY_ASSETS / "cfm-km-pl-cpu-s3.safetensors")
    assert new.checkpoint != old.checkpoint and _key(new) != _key(old)
    new_key = EpisodeKey("0500-0515", 1, new.name, "replay", 0, 10, checkpoint=new.checkpoint)
    assert new_key.id() not in completed_ids(out)  # resume reruns it: no record of the old weights counts
    # The task made before the retrain: its worker finds other weights than its key names and refuses.
    with pytest.raises(InputError, match="retrained or replaced"):
        build_controller(old_key, world, dict(old.factory_options()))
    assert build_controller(new_key, world, dict(new.factory_options())).checkpoint == default
    # A reference that is not the key's is refused too: the key and the weights loaded are one.
    with pytest.raises(InputError, match="is not the task's"):
        build_controller(old_key, world, dict(new.factory_options()))


def test_the_ego_and_the_traffic_name_one_checkpoint_with_one_hash():
    """One convention: the sha256 of the weights file, 16 hex digits in the key's `checkpoint`, its first
    12 in the traffic item's name (the committed records hold both lengths)."""
    ego = specs.validate_controller("cfm-km-pl")
    traffic = specs.parse_traffic("cfm-km-pl")
    (item,) = traffic.items
    assert item.ref == ego.ref  # the same file, the same weights
    assert item.name == f"cfm-km-pl@cfm-km-pl-cpu-s1#{ego.checkpoint[:12]}" == traffic.text
    assert len(ego.checkpoint) == 16 and item.controller == "cfm-km-pl"


def test_controllers_without_checkpoints_keep_an_empty_identity():
    for name in ("idm", "expert", "keep-lane", "dfm-km-mpc"):
        assert specs.validate_controller(name).checkpoint == ""


def test_each_checkpoint_is_loaded_once_per_process(tmp_path, monkeypatch):
    """Item 5: --controller, --traffic and a second validation of the same file load it once."""
    import ppuu.control.catalog

    path = _copy(POLICY_ASSETS / "cfm-km-pl-cpu-s3", tmp_path / "once")
    loads = []
    real = ppuu.control.catalog.make_controller
    monkeypatch.setattr(ppuu.control.catalog, "make_controller",
                        lambda name, **kw: loads.append(kw.get("checkpoint")) or real(name, **kw))
    specs.validate_controller(f"cfm-km-pl@{path}")
    specs.validate_controller(f"cfm-km-pl@{path}")
    specs.validate_traffic(f"replay:0.5,cfm-km-pl@{path}:0.5")
    assert loads == [str(path)]
    path.write_bytes(path.read_bytes()[:-8])  # a changed file is checked again (and now refused)
    with pytest.raises(InputError, match="sha256"):
        specs.validate_controller(f"cfm-km-pl@{path}")


def test_a_pickle_disguised_as_safetensors_is_refused_up_front_and_never_unpickled(tmp_path, monkeypatch):
    path = _copy(POLICY_ASSETS / "cfm-km-pl-cpu-s1", tmp_path / "disguised")
    path.write_bytes(pickle.dumps({"w": torch.zeros(2)}))

    def no_unpickling(*args, **kwargs):
        raise AssertionError("a checkpoint was unpickled")

    monkeypatch.setattr(pickle, "loads", no_unpickling)
    monkeypatch.setattr(pickle, "load", no_unpickling)
    monkeypatch.setattr(torch, "load", no_unpickling)
    for flag, call in (("--controller", lambda: specs.validate_controller(f"cfm-km-pl@{path}")),
                       ("--traffic", lambda: specs.validate_traffic(f"cfm-km-pl@{path}"))):
        with pytest.raises(InputError) as err:
            call()
        assert str(err.value).startswith(flag) and "disguised" in str(err.value)
        assert "\n" not in str(err.value)


# -- item 8: declared ranges ----------------------------------------------------------------------


@pytest.mark.parametrize("controller, option, value, shown", [
    ("dfm-km-mpc", "horizon", "100000", "[2, 200]"),
    ("dfm-km-mpc", "horizon", "1", "[2, 200]"),
    ("cfm-km-mpc", "horizon", "0", "[1, 200]"),
    ("idm", "desired_speed", "0", "(0, 60]"),
    ("idm", "desired_speed", "-3", "(0, 60]"),
    ("idm", "max_accel", "0", "(0, 10]"),
    ("keep-lane", "min_speed", "0", "(0, 60]"),
    ("dfm-km-mpc", "offroad_weight", "-1", ">= 0"),
    ("dfm-km-mpc", "proximity_weight", "-0.5", ">= 0"),
    ("dfm-km-mpc", "gamma", "0", "(0, 1]"),
    ("dfm-km-mpc", "iterations", "-1", "[0, 1000]"),
    ("dfm-km-mpc", "min_pixel", "1", "[0, 1)"),
    ("dfm-km-mpc-fast", "replan_every", "0", "[1, 100]"),
    ("cfm-km-mpc", "lane_weight", "-1", ">= 0"),
])
def test_options_outside_their_declared_range_are_refused(controller, option, value, shown):
    with pytest.raises(InputError) as err:
        specs.validate_controller(controller, f"{option}={value}")
    msg = str(err.value)
    assert f"{controller} option {option}: " in msg and "is outside the allowed range" in msg
    assert shown in msg and value.lstrip("-") in msg, msg


@pytest.mark.parametrize("controller, options", [
    ("dfm-km-mpc", "horizon=200,iterations=0,offroad_weight=0,gamma=1"),
    ("dfm-km-mpc", "offroad_weight=28.8"),  # the values of the committed records
    ("dfm-km-mpc", "predict_every=4,min_pixel=0.01"),
    ("dfm-km-mpc-fast", "replan_every=4"),
    ("idm", "desired_speed=0.5,time_headway=0,min_gap=0"),
    ("cfm-km-mpc", "horizon=1,offroad_weight=0"),
])
def test_options_inside_their_range_are_accepted(controller, options):
    assert specs.validate_controller(controller, options).options == options


def test_every_numeric_option_declares_a_range():
    """Each number a user can set has its bounds next to its field (ppuu.bounds.bounded)."""
    from ppuu.control.base import config_fields
    from ppuu.control.catalog import CATALOG

    missing = [f"{name}:{opt}" for name, e in CATALOG.items() for opt, f in config_fields(e.factory).items()
               if "." not in opt and f.type in (int, float) and f.bounds is None]
    assert missing == []
