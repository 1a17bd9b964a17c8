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
    spec = importlib.util.spec_from_file_location(f"script_{name}", REPO / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
    monkeypatch.setattr(module, "run_batch", _never)
    import cosim.scenarios

    monkeypatch.setattr(cosim.scenarios, "run_stress", _never)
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
    monkeypatch.setattr(module, "run_batch", _never)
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
