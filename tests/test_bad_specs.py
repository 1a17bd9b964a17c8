"""Every bad spec or flag of the front ends: exit status 2, one line on stderr, nothing run or written.

The table covers each spec kind (issue 7 item 3, issue 11): traffic, controller (name, checkpoint,
options, predictor), SUMO overrides, counts, the data directory, the slot, the vehicle, the output file,
the stress sweep, and evaluate.py's methods.  Cases run `main()` in-process (the world is built once)
with the batch runner replaced by a function that fails the test, so a spec that slipped through would
show; one case runs the real command line.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _script(name: str):
    """The command of scripts/NAME.py (cosim.cli.NAME)."""
    return importlib.import_module(f"cosim.cli.{name}")


def _never(*args, **kwargs):
    raise AssertionError("an episode ran although the input was bad")


RUN_COSIM_CASES = [
    # (id, argv, what the line must say)
    ("traffic-unknown", ["--traffic", "foo"], "unknown traffic 'foo'"),
    ("traffic-negative-share", ["--traffic", "replay:-1,idm"], "must be a finite number >= 0"),
    ("traffic-nan-share", ["--traffic", "replay:nan,idm:1"], "must be a finite number >= 0"),
    ("traffic-bad-share", ["--traffic", "replay:half"], "is not a number"),
    ("traffic-zero-total", ["--traffic", "replay:0"], "add up to a positive number"),
    ("traffic-twice", ["--traffic", "idm:0.5,idm:0.5"], "listed twice"),
    ("traffic-checkpoint", ["--traffic", "idm@x.safetensors"], "takes no checkpoint"),
    ("traffic-stale-hash", ["--traffic", "cfm-km-pl@cfm-km-pl-cpu-s1#000000000000"], "retrained or replaced"),
    ("traffic-policy-missing", ["--traffic", "cfm-km-pl@no-such-policy"], "no such checkpoint"),
    ("traffic-policy-same-twice", ["--traffic", "cfm-km-pl,cfm-km-pl@cfm-km-pl-cpu-s1"], "twice"),
    ("controller-unknown", ["--controller", "nope"], "unknown controller"),
    ("controller-checkpoint", ["--controller", "idm@ckpt.safetensors"], "takes no checkpoint"),
    ("options-unknown-field", ["--controller", "idm", "--options", "lr=1"], "unknown idm option 'lr'"),
    ("options-no-options", ["--controller", "expert", "--options", "lr=1"], "takes no options"),
    ("options-nan", ["--controller", "dfm-km-mpc", "--options", "lr=nan"], "finite"),
    ("options-type", ["--controller", "dfm-km-mpc", "--options", "iterations=x"], "cannot read 'x' as int"),
    ("options-malformed", ["--controller", "dfm-km-mpc", "--options", "oops"], "expected name=value"),
    ("options-invalid-config", ["--controller", "dfm-km-mpc", "--options", "lr=-1"], "lr"),
    # Issue 16 item 8: values outside each field's declared range (ppuu.bounds).
    ("options-horizon-huge", ["--controller", "dfm-km-mpc", "--options", "horizon=100000"],
     "dfm-km-mpc option horizon: 100000 is outside the allowed range [2, 200]"),
    ("options-cfm-horizon-huge", ["--controller", "cfm-km-mpc", "--options", "horizon=100000"],
     "cfm-km-mpc option horizon: 100000 is outside the allowed range [1, 200]"),
    ("options-speed-negative", ["--controller", "idm", "--options", "desired_speed=-5"],
     "idm option desired_speed: -5.0 is outside the allowed range (0, 60]"),
    ("options-speed-zero", ["--traffic", "idm", "--controller", "idm", "--options", "desired_speed=0"],
     "idm option desired_speed: 0.0 is outside"),
    ("options-weight-negative", ["--controller", "dfm-km-mpc", "--options", "offroad_weight=-1"],
     "dfm-km-mpc option offroad_weight: -1.0 is outside the allowed range >= 0"),
    ("options-cfm-weight-negative", ["--controller", "cfm-km-mpc", "--options", "offroad_weight=-0.1"],
     "offroad_weight: -0.1 is outside"),
    ("options-schedule-zero", ["--controller", "dfm-km-mpc", "--options", "replan_every=0"], "replan_every"),
    ("traffic-underscore-share", ["--traffic", "replay:1_0,idm"], "share '1_0' of 'replay': write a plain"),
    ("traffic-inf-share", ["--traffic", "replay:inf,idm"], "must be a finite number >= 0"),
    ("traffic-unicode-share", ["--traffic", "replay:\u0661,idm"], "write a plain decimal number"),
    ("predictor-unknown", ["--controller", "dfm-km-mpc", "--predictor", "nope"], "--predictor 'nope'"),
    ("predictor-oracle-sumo", ["--controller", "dfm-km-mpc", "--predictor", "oracle", "--traffic", "sumo"],
     "needs --traffic replay"),
    ("sumo-field", ["--sumo", "bogus=1"], "--sumo 'bogus=1'"),
    ("sumo-nan", ["--sumo", "sublane_resolution=nan"], "finite number"),
    ("sublane-negative", ["--sublane", "-1"], "--sublane"),
    ("episodes-negative", ["--episodes", "-1"], "--episodes -1: must be >= 1"),
    ("episodes-zero", ["--episodes", "0"], "--episodes 0"),
    ("workers-zero", ["--workers", "0"], "--workers 0"),
    ("max-steps-zero", ["--max-steps", "0"], "--max-steps 0"),
    ("seed-negative", ["--seed", "-3"], "--seed -3"),
    ("data-missing", ["--data", "/nonexistent/dir"], "--data /nonexistent/dir: no such directory"),
    ("slot-unknown-in-data", ["@DATA", "--slot", "0400-0415"], "trajectories-0400-0415.txt"),
    ("slot-unknown-bundled", ["--slot", "9999-9999"], "--slot '9999-9999'"),
    ("vehicle-not-in-log", ["@DATA", "--vehicle", "999999"], "--vehicle 999999: not in the log"),
    ("out-directory", ["--out", "@TMP"], "is a directory"),
    ("out-unwritable", ["--out", "/proc/no-such-dir/r.jsonl"], "cannot write there"),
    ("stress-decel", ["--scenario", "stress", "--stress-decel", "x"], "--stress-decel"),
    ("stress-controller", ["--scenario", "stress", "--controller", "nope"], "unknown controller"),
]


@pytest.mark.parametrize("case", RUN_COSIM_CASES, ids=[c[0] for c in RUN_COSIM_CASES])
def test_run_cosim_bad_input_is_one_line_and_exit_2(case, slot_dir, tmp_path, capsys, monkeypatch):
    _, argv, expected = case
    module = _script("run_cosim")
    monkeypatch.setattr("cosim.eval.evaluate.run_batch", _never)
    import cosim.eval.scenarios

    monkeypatch.setattr(cosim.eval.scenarios, "run_stress", _never)
    out = tmp_path / "r.jsonl"
    argv = [a.replace("@TMP", str(tmp_path)) for a in argv]
    if "@DATA" in argv:
        argv = ["--data", str(slot_dir)] + [a for a in argv if a != "@DATA"]
    if "--out" not in argv:
        argv += ["--out", str(out)]
    rc = module.main(argv + ["--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "\n" not in err and err.startswith("error: ") and expected in err, err
    assert not out.exists()


def _copy_checkpoint(src: Path, dst: Path) -> Path:
    """A copy of checkpoint `src` (stem) as `dst` (stem) -> the weights path."""
    import shutil

    for suffix in (".safetensors", ".json"):
        shutil.copyfile(src.with_name(src.name + suffix), dst.with_name(dst.name + suffix))
    return dst.with_name(dst.name + ".safetensors")


def _bad_checkpoint(kind: str, what: str, root: Path) -> Path:
    """A checkpoint of `what` ('policy': the shipped cfm-km-pl s1; 'forward': dfm-km-cpu / cfm-km-cpu)
    spoilt as `kind` says, under `root` -> its weights path."""
    import hashlib
    import json

    from ppuu.models import ASSETS as FM_ASSETS
    from ppuu.models.policy import ASSETS as POLICY_ASSETS

    src = {"policy": POLICY_ASSETS / "cfm-km-pl-cpu-s1", "forward": FM_ASSETS / "dfm-km-cpu",
           "cfm-km": FM_ASSETS / "cfm-km-cpu", "cfm-policy": POLICY_ASSETS / "cfm-pl-cpu-s1"}[what]
    wpath = _copy_checkpoint(src, root / f"{kind}-{what}")
    jpath = wpath.with_suffix(".json")
    meta = json.loads(jpath.read_text())
    if kind == "config-mismatch":  # a config that disagrees with its weights
        key = "hidden" if "hidden" in meta["config"] else "nfeature"
        meta["config"][key] //= 2
        jpath.write_text(json.dumps(meta))
    elif kind == "truncated":  # cut short, the JSON's hash of the cut file (only safetensors notices)
        data = wpath.read_bytes()[: wpath.stat().st_size // 2]
        wpath.write_bytes(data)
        meta["weights_sha256"] = hashlib.sha256(data).hexdigest()
        jpath.write_text(json.dumps(meta))
    elif kind == "truncated-stale-hash":
        wpath.write_bytes(wpath.read_bytes()[:1000])
    elif kind == "bad-json":
        jpath.write_text(jpath.read_text()[:200])
    elif kind == "json-directory":  # unreadable (as root, a mode-000 file is still readable)
        jpath.unlink()
        jpath.mkdir()
    elif kind == "json-symlink-loop":
        jpath.unlink()
        jpath.symlink_to(jpath.name)
    elif kind != "wrong-method":
        raise ValueError(kind)
    return wpath


BAD_CHECKPOINT_CASES = [
    # (id, kind, what, argv with @CKPT for the checkpoint path, what the line must say besides the path)
    ("controller-config-mismatch", "config-mismatch", "policy", ["--controller", "cfm-km-pl@@CKPT"],
     "config/weights mismatch"),
    ("controller-truncated", "truncated", "policy", ["--controller", "cfm-km-pl@@CKPT"],
     "unreadable safetensors"),
    ("controller-stale-hash", "truncated-stale-hash", "policy", ["--controller", "cfm-km-pl@@CKPT"],
     "does not match weights_sha256"),
    ("controller-bad-json", "bad-json", "policy", ["--controller", "cfm-km-pl@@CKPT"], "not valid JSON"),
    ("controller-json-unreadable", "json-directory", "policy", ["--controller", "cfm-km-pl@@CKPT"],
     "cannot read"),
    ("controller-json-symlink-loop", "json-symlink-loop", "policy", ["--controller", "cfm-km-pl@@CKPT"],
     "Too many levels of symbolic links"),
    ("controller-wrong-method", "wrong-method", "cfm-policy", ["--controller", "cfm-km-pl@@CKPT"],
     "a cfm-pl policy, not cfm-km-pl"),
    ("cfm-km-mpc-config-mismatch", "config-mismatch", "cfm-km", ["--controller", "cfm-km-mpc@@CKPT"],
     "config/weights mismatch"),
    ("traffic-config-mismatch", "config-mismatch", "policy", ["--traffic", "replay:0.5,cfm-km-pl@@CKPT:0.5"],
     "config/weights mismatch"),
    ("traffic-truncated", "truncated", "policy", ["--traffic", "cfm-km-pl@@CKPT"], "unreadable safetensors"),
    ("traffic-json-unreadable", "json-directory", "policy", ["--traffic", "cfm-km-pl@@CKPT"], "cannot read"),
    ("traffic-json-symlink-loop", "json-symlink-loop", "policy", ["--traffic", "cfm-km-pl@@CKPT"],
     "Too many levels of symbolic links"),
    ("predictor-config-mismatch", "config-mismatch", "forward",
     ["--controller", "dfm-km-mpc", "--predictor", "dfm-km@@CKPT"], "config/weights mismatch"),
    ("predictor-truncated", "truncated", "forward",
     ["--controller", "dfm-km-mpc", "--predictor", "dfm-km@@CKPT"], "unreadable safetensors"),
    ("predictor-json-symlink-loop", "json-symlink-loop", "forward",
     ["--controller", "dfm-km-mpc", "--predictor", "dfm-km@@CKPT"], "Too many levels of symbolic links"),
]


@pytest.mark.parametrize("case", BAD_CHECKPOINT_CASES, ids=[c[0] for c in BAD_CHECKPOINT_CASES])
def test_bad_checkpoints_are_refused_before_the_first_episode(case, tmp_path, capsys, monkeypatch):
    """Issue 16 item 5: each of these became an `outcome: error` record (exit 1, retried on every rerun;
    two printed tracebacks).  Now every checkpoint a flag names is loaded and checked up front: one line
    naming the flag and the file, exit 2, no record."""
    _, kind, what, argv, expected = case
    ckpt = _bad_checkpoint(kind, what, tmp_path)
    module = _script("run_cosim")
    monkeypatch.setattr("cosim.eval.evaluate.run_batch", _never)
    out = tmp_path / "r.jsonl"
    argv = [a.replace("@CKPT", str(ckpt)) for a in argv]
    rc = module.main(argv + ["--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "\n" not in err and err.startswith("error: ") and expected in err, err
    flag = argv[[i for i, a in enumerate(argv) if str(ckpt) in a][0] - 1]
    assert err.startswith(f"error: {flag} ") and ckpt.stem in err, err  # names the flag and the file
    assert not out.exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_read_only_out_directory(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        rc = _script("run_cosim").main(["--out", str(ro / "r.jsonl")])
    finally:
        ro.chmod(0o700)
    assert rc == 2 and "cannot write there" in capsys.readouterr().err


EVALUATE_CASES = [
    ("methods-unknown", ["--methods", "nope"], "unknown controller"),
    ("methods-options", ["--methods", "idm::lr=1"], "unknown idm option"),
    ("traffic-unknown", ["--traffic", "replay,foo"], "unknown traffic 'foo'"),
    ("traffic-mix-share", ["--traffic", "replay;replay:-1,idm"], ">= 0"),
    ("episodes-negative", ["--episodes", "-1"], "--episodes -1"),
    ("slot-unknown", ["@DATA", "--slots", "0400-0415"], "trajectories-0400-0415.txt"),
]


@pytest.mark.parametrize("case", EVALUATE_CASES, ids=[c[0] for c in EVALUATE_CASES])
def test_evaluate_bad_input_is_one_line_and_exit_2(case, slot_dir, tmp_path, capsys, monkeypatch):
    _, argv, expected = case
    module = _script("evaluate")
    monkeypatch.setattr("cosim.eval.evaluate.run_batch", _never)
    out = tmp_path / "r.jsonl"
    if "@DATA" in argv:
        argv = [a for a in argv if a != "@DATA"]
    rc = module.main(["--data", str(slot_dir), "--out", str(out)] + argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and expected in err, err
    assert not out.exists()


def test_the_command_line_exits_2_with_one_line(tmp_path):
    out = tmp_path / "r.jsonl"
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "run_cosim.py"), "--traffic", "foo",
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "unknown traffic 'foo'" in proc.stderr
    assert not out.exists()
