"""The distribution: the wheel carries the network, the checkpoints, the ego lists and the commands, and
its console command runs an episode from anywhere; every command's --help is parsed without torch.

The wheel is built from a copy of the sources (pyproject.toml, README.md, cosim/, ppuu/), so that a
stale build/ of the checkout cannot add files a fresh build would not have.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from cosim.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
ENTRY_POINT = "i80-cosim = cosim.cli:main"


def _build_wheel(tmp: Path) -> Path:
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for pkg in ("cosim", "ppuu"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    out = tmp / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
                    str(src), "-w", str(out)], check=True, capture_output=True, text=True, timeout=240)
    (wheel,) = out.glob("i80_cosim-*.whl")
    return wheel


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    return _build_wheel(tmp_path_factory.mktemp("dist"))


def _shipped(pattern: str) -> list[str]:
    return sorted(p.relative_to(ROOT).as_posix() for p in ROOT.glob(pattern))


def test_the_wheel_holds_the_nets_checkpoints_ego_lists_and_commands(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        nets = _shipped("cosim/sumo_nets/i80/*.xml")
        assert {"cosim/sumo_nets/i80/i80.net.xml", "cosim/sumo_nets/i80/i80_hov.net.xml"} <= set(nets)
        for net in nets:  # byte for byte: the recording cache key hashes the net's bytes
            assert z.read(net) == (ROOT / net).read_bytes(), net
        checkpoints = _shipped("ppuu/assets/*/*.safetensors") + _shipped("ppuu/assets/*/*.json")
        assert len(checkpoints) >= 2 * 12, checkpoints  # 3 forward models, 9 policies and the check batch
        egos = _shipped("cosim/data/*.json")
        assert "cosim/data/test-egos.json" in egos
        commands = ["cosim/cli/__init__.py", "cosim/cli/__main__.py",
                    *(f"cosim/cli/{module}.py" for module, _ in COMMANDS.values())]
        missing = [n for n in nets + checkpoints + egos + commands if n not in names]
        assert missing == []
        (entry_points,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        text = z.read(entry_points).decode()
    assert "[console_scripts]" in text and ENTRY_POINT in text, text


def test_no_command_imports_torch_to_parse_its_flags():
    """`i80-cosim COMMAND --help` and `python scripts/NAME.py --help`, every command in one interpreter:
    torch is not imported when the parser is done (it costs seconds; only running a command needs it)."""
    probe = """
import json, runpy, sys
from cosim.cli import COMMANDS, main
leaked = []
def check(label, call):
    try:
        call()
    except SystemExit as exc:
        assert exc.code in (0, None), (label, exc.code)
    if "torch" in sys.modules and not leaked:
        leaked.append(label)
check("i80-cosim --help", lambda: main(["--help"]))
for name, (module, _) in COMMANDS.items():
    check(f"i80-cosim {name} --help", lambda: main([name, "--help"]))
    sys.argv = [f"scripts/{module}.py", "--help"]
    check(f"scripts/{module}.py --help", lambda: runpy.run_path(sys.argv[0], run_name="__main__"))
check("make-dataset record --help", lambda: main(["make-dataset", "record", "--help"]))
print(json.dumps(leaked))
"""
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [], "imported torch while parsing"


def test_the_command_line_lists_its_commands_and_refuses_an_unknown_one(capsys):
    from cosim.cli import main

    assert main([]) == 0
    text = capsys.readouterr().out
    assert all(name in text for name in COMMANDS)
    assert main(["nope"]) == 2
    assert "unknown command 'nope'" in capsys.readouterr().err


@pytest.mark.slow
def test_pip_install_of_the_wheel_runs_an_episode_from_elsewhere(wheel, tmp_path):
    """A fresh venv, the wheel installed without deps, then `i80-cosim run` from a directory with no
    checkout in it.  torch, SUMO and the rest come from this interpreter's site-packages, put on the new
    venv's path by a .pth line (a plain directory: the .pth files in it, the checkout's editable finder
    among them, are not run, so only the wheel provides cosim and ppuu)."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True, timeout=60).stdout.strip()
    Path(purelib, "deps-of-the-test.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-deps", str(wheel)], check=True,
                   timeout=240)
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = {**os.environ, "I80_COSIM_CACHE": str(tmp_path / "cache"), "PYTHONPATH": ""}
    where = subprocess.run([str(py), "-c", "import cosim, cosim.sim.network as n; print(cosim.__file__); "
                            "print(n.DEFAULT_NET.is_file())"], cwd=cwd, env=env, capture_output=True,
                           text=True, timeout=120, check=True).stdout.split()
    assert str(venv) in where[0] and where[1] == "True", where
    run = subprocess.run([str(venv / "bin" / "i80-cosim"), "run", "--episodes", "1", "--controller", "idm",
                          "--max-steps", "30", "--quiet"], cwd=cwd, env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "1 episode(s): controller idm" in run.stdout, run.stdout
