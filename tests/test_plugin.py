"""A user's controller by its 'module:Class' path (or an entry point's name) through run, evaluate and
table1; the one-line errors of a bad plugin; the key naming the plugin's code; `cosim.run_episode`."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest

from cosim.api import run_episode
from cosim.cli import evaluate, run_cosim, table1
from cosim.errors import InputError
from cosim.eval.evaluate import Task, run_batch, run_task
from cosim.learn.egos import FORMAT, VERSION
from cosim.runtime.episode import EpisodeConfig
from cosim.runtime.results import EpisodeKey, read_results
from cosim.runtime.specs import validate_controller
from ppuu.control import catalog

ROOT = Path(__file__).resolve().parents[1]
PLUGINS = ROOT / "tests" / "plugins"
SLOT = "0500-0515"
PLUGIN = "my_controllers:CruiseController"
VOLATILE = {"ms_per_step", "ms_controller", "code_version"}


@pytest.fixture(autouse=True)
def plugin_path(monkeypatch):
    """tests/plugins importable, as PYTHONPATH=tests/plugins makes it for a user's command."""
    monkeypatch.syspath_prepend(str(PLUGINS))


def _canonical() -> str:
    return f"{PLUGIN}#{catalog.code_hash(PLUGIN)}"


def _strip(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in VOLATILE}


@pytest.fixture(scope="module")
def ego_list(world, tmp_path_factory):
    """A test-ego list of one episode vehicle of the fixture slot, for table1 (as test_table1's)."""
    vid = world.pick_vehicles(SLOT, 1)[0]
    doc = {"format": FORMAT, "version": VERSION, "dataset": {"manifest_sha256": "f" * 64},
           "sources": {SLOT: {"sha256": world.slot_sha256(SLOT), "minutes": None, "seed": None}},
           "egos": {SLOT: [[int(vid), int(world.log(SLOT).track(vid).frames[0])]]}}
    path = tmp_path_factory.mktemp("egos") / "egos.json"
    path.write_text(json.dumps(doc))
    return path


def test_a_plugin_runs_through_run_evaluate_and_table1(slot_dir, ego_list, tmp_path, capsys):
    common = ["--data", str(slot_dir), "--max-steps", "3", "--traffic", "replay"]
    assert run_cosim.main(["--controller", f"{PLUGIN},speed=12", "--episodes", "1", "--quiet",
                           "--out", str(tmp_path / "run.jsonl"), *common]) == 0
    assert evaluate.main(["--methods", f"{PLUGIN}::speed=12", "--episodes", "1", "--slots", SLOT,
                          "--out", str(tmp_path / "eval.jsonl"), *common]) == 0
    assert table1.main(["--methods", PLUGIN, "--seeds", "1", "--episodes", "1", "--egos-file", str(ego_list),
                        "--out", str(tmp_path / "t1.jsonl"), "--no-progress", *common]) == 0
    printed = capsys.readouterr().out
    (run,), (ev,), (t1,) = ([json.loads(line) for line in (tmp_path / f"{n}.jsonl").read_text().splitlines()]
                            for n in ("run", "eval", "t1"))
    # The key names the plugin by its path and its module's code; the episode ran (3 steps, a timeout).
    assert run["controller"] == ev["controller"] == t1["controller"] == _canonical()
    assert (run["options"], ev["options"], t1["options"]) == ("speed=12", "speed=12", "")
    assert [r["outcome"] for r in (run, ev, t1)] == ["timeout"] * 3 and run["steps"] == 3
    assert _strip(run) == _strip(ev)  # one key, one result, whichever front end ran it
    assert f"| {PLUGIN} | replay |" in printed  # table1's row label: the method as given


LIGHT = """from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HoldConfig:
    a0: float = 0.0


class Hold:
    def __init__(self, hold: HoldConfig = HoldConfig()) -> None:
        self.hold = hold

    def reset(self, ids=()) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        return np.tile([self.hold.a0, 0.0], (len(obs), 1))
"""
"""A plugin that imports no torch (my_controllers does, through ppuu.control.baselines): a fresh
interpreter resolves it in well under a second."""


def test_a_pool_worker_resolves_the_plugin_from_the_key_string(tmp_path, monkeypatch):
    """What travels to a worker is the key's string; a fresh interpreter (no spec parsed, the plugin
    directory on PYTHONPATH only) imports, checks and builds the controller from it."""
    monkeypatch.syspath_prepend(str(tmp_path))
    _write(tmp_path, "light_ctrl", LIGHT)
    spec = validate_controller("light_ctrl:Hold", "a0=-1.5")
    task = Task(EpisodeKey(SLOT, 1, spec.name, "replay", 0, 10, options=spec.options))
    assert pickle.loads(pickle.dumps(task)).key.controller == spec.name
    assert spec.name == f"light_ctrl:Hold#{catalog.code_hash('light_ctrl:Hold')}"
    probe = ("import sys; from cosim.runtime.controller_factory import build_controller; "
             "from cosim.runtime.results import EpisodeKey; "
             "c = build_controller(EpisodeKey('s', 1, sys.argv[1], options=sys.argv[2]), None); "
             "print(type(c).__module__, c.hold.a0, 'torch' in sys.modules)")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    out = subprocess.run([sys.executable, "-c", probe, spec.name, spec.options], capture_output=True,
                         text=True, env=env, cwd=tmp_path, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["light_ctrl", "-1.5", "False"]


@pytest.mark.slow  # spawned workers import torch and start SUMO: ~30 s
def test_a_process_pool_runs_the_plugin(slot_dir, tmp_path):
    out = tmp_path / "r.jsonl"
    cmd = [sys.executable, str(ROOT / "scripts" / "run_cosim.py"), "--data", str(slot_dir), "--episodes", "2",
           "--workers", "2", "--max-steps", "3", "--controller", PLUGIN, "--traffic", "replay", "--out",
           str(out), "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(PLUGINS)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert [r.outcome for r in read_results(out)] == ["timeout"] * 2


def _write(tmp_path: Path, name: str, source: str) -> str:
    (tmp_path / f"{name}.py").write_text(source)
    sys.modules.pop(name, None)
    return name


BAD = [
    ("nowhere_xyz:Ctrl", "plugin nowhere_xyz:Ctrl: cannot import module nowhere_xyz (ModuleNotFoundError"),
    (f"{PLUGIN}x", f"plugin {PLUGIN}x: module my_controllers has no attribute 'CruiseControllerx'"),
    ("my_controllers:np", "plugin my_controllers:np: a module, not a controller class or factory"),
    ("plug_bad:NoAct", "plugin plug_bad:NoAct: class NoAct is not a controller: no act"),
    ("plug_raises:X", "plugin plug_raises:X: cannot import module plug_raises (ZeroDivisionError"),
    ("my_controllers:", "plugin 'my_controllers:': expected module:Class"),
    (f"{PLUGIN}#0123456789abcdef", "its module's code changed"),
    (f"{PLUGIN},speed=99", "option speed: 99.0 is outside the allowed range [0, 40]"),
    (f"{PLUGIN},speed", "options 'speed': expected name=value"),
]


@pytest.mark.parametrize(("spec", "expected"), BAD, ids=[b[0] for b in BAD])
def test_a_bad_plugin_is_one_line_naming_the_spec(spec, expected, tmp_path, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(tmp_path))
    _write(tmp_path, "plug_bad", "class NoAct:\n    def reset(self, ids=()):\n        pass\n\n"
                                 "def broken():\n    return object()\n")
    _write(tmp_path, "plug_raises", "X = 1 / 0\n")
    monkeypatch.setattr("cosim.eval.evaluate.run_batch", lambda *a, **k: pytest.fail("ran a bad spec"))
    rc = run_cosim.main(["--controller", spec, "--max-steps", "3", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith(f"error: --controller {spec!r}: "), err
    assert expected in err


def test_a_factory_that_builds_no_controller_fails_its_episode(world, slot_dir, tmp_path, monkeypatch):
    """A factory (not a class) can only be checked once built, in the episode: an error record."""
    monkeypatch.syspath_prepend(str(tmp_path))
    _write(tmp_path, "plug_factory", "def broken():\n    return object()\n")
    validate_controller("plug_factory:broken")  # a callable: accepted when parsed
    vid = world.pick_vehicles(SLOT, 1)[0]
    start = int(world.log(SLOT).track(vid).frames[0])
    record = run_task(Task(EpisodeKey(SLOT, vid, "plug_factory:broken", "replay", 0, start),
                           data_dir=str(slot_dir)))
    assert record.outcome == "error"
    assert "plug_factory:broken: what it built (object) is not a controller: no reset or act" in record.error


def test_the_key_names_the_plugin_code_so_an_edit_is_a_new_key(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    source = (PLUGINS / "my_controllers.py").read_text()
    _write(tmp_path, "edited_ctrl", source)
    before = validate_controller("edited_ctrl:CruiseController").name
    assert before == f"edited_ctrl:CruiseController#{catalog.code_hash('edited_ctrl:CruiseController')}"
    assert validate_controller(before).name == before  # a key's own name validates as itself
    (tmp_path / "edited_ctrl.py").write_text(source + "\n# tuned\n")
    after = validate_controller("edited_ctrl:CruiseController").name
    assert after != before and after.startswith("edited_ctrl:CruiseController#")
    # A worker resolving the old key's name finds other code: it refuses rather than record under it.
    with pytest.raises(catalog.PluginError, match="code changed"):
        catalog.entry(before)


def test_an_entry_point_names_a_plugin(tmp_path, monkeypatch):
    """An installed package's `[project.entry-points."i80_cosim.controllers"]`: here a dist-info on
    sys.path, as pip leaves one."""
    dist = tmp_path / "my_plugins-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-plugins\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{catalog.PLUGIN_GROUP}]\ncruise = {PLUGIN}\nidm = {PLUGIN}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert catalog.plugin_entry_points()["cruise"] == PLUGIN
    # One key for the entry point and the path; a catalog name wins over an entry point.
    assert validate_controller("cruise,speed=12").name == _canonical()
    assert validate_controller("idm").name == "idm"
    from cosim.runtime.specs import split_method

    assert split_method("cruise:oracle") == ("cruise", "oracle")
    assert split_method(f"{PLUGIN}:oracle:a=1") == (PLUGIN, "oracle:a=1")


def test_import_cosim_is_cheap_and_exports_run_episode(tmp_path):
    """`cosim.run_episode` is looked up on first use; `import cosim` imports no torch.  (In a subprocess:
    under pytest, tests/ comes first on sys.path and `cosim` is the namespace package of tests/cosim.)"""
    probe = ("import sys, cosim; f = cosim.run_episode; assert 'torch' not in sys.modules; "
             "from cosim.api import run_episode; assert f is run_episode; print('ok')")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_run_episode_takes_a_name_a_spec_or_an_instance(world, slot_dir):
    from my_controllers import CruiseConfig, CruiseController

    by_name = run_episode("idm", data=slot_dir, max_steps=3)
    vid = world.pick_vehicles(SLOT, 1)[0]
    assert by_name.vehicle_id == vid and by_name.outcome == "timeout" and by_name.steps == 3
    # The same record as the batch's (the command line's) for that key.
    task = Task(by_name.key(), EpisodeConfig(max_steps=3), data_dir=str(slot_dir))
    assert _strip(asdict(run_task(task))) == _strip(asdict(by_name))
    by_spec = run_episode(f"{PLUGIN},speed=12", data=slot_dir, max_steps=3)
    assert (by_spec.controller, by_spec.options) == (_canonical(), "speed=12")
    instance = run_episode(CruiseController(CruiseConfig(speed=12.0)), data=slot_dir, max_steps=3)
    assert instance.controller == _canonical() and instance.options == ""
    assert _strip(asdict(instance)) == _strip(asdict(by_spec)) | {"options": ""}
    with pytest.raises(InputError, match="an instance comes configured"):
        run_episode(CruiseController(), options="speed=3", data=slot_dir)
    with pytest.raises(InputError, match="not a controller"):
        run_episode(object(), data=slot_dir)
    with pytest.raises(InputError, match="--vehicle 999999"):
        run_episode("idm", vehicle_id=999999, data=slot_dir)


def test_run_batch_refuses_a_key_without_a_start_frame(slot_dir):
    task = Task(EpisodeKey(SLOT, 42, "idm"), data_dir=str(slot_dir))
    with pytest.raises(InputError, match=f"vehicle 42 in slot {SLOT}: no start frame"):
        run_batch([task], progress=False)
