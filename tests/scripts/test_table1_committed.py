"""table1 --report over the committed records finds every record it found when they were written.

The keys of a grid are made from its specs (`cosim.runtime.keys.episode_key`: controller name, the hash of the
weights each ego and traffic policy loads, the predictor, the cap, the protocol) and the world's data
identity.  Each committed table (docs/data/table1/*.md) was written with its arguments in NAME.config.json,
which also says how many of the grid's episodes it counted; rebuilding it from the committed records must
count all of them again and give the same table.  A change of how keys are made (a hash convention, a
canonical name, a default checkpoint) that changes a committed record's id fails here.

The data identity is taken from the records themselves (one data hash per slot, one net hash), so the
test needs none of the 15-minute recordings: what it checks is the specs' part of the key.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from cosim.runtime.results import read_results

ROOT = Path(__file__).resolve().parents[2]
TABLES = ROOT / "docs" / "data" / "table1"
CONFIGS = sorted(TABLES.glob("*.config.json"))


def _argv(arguments: dict, out: Path, table: Path) -> list[str]:
    argv = ["--methods", arguments["methods"], "--traffic", arguments["traffic"],
            "--seeds", arguments["seeds"], "--episodes", str(arguments["episodes"]),
            "--max-steps", str(arguments["max_steps"]),
            "--protocol", arguments.get("protocol", "strict"), "--out", str(out), "--table", str(table),
            "--report", "--no-progress"]
    for item in arguments["scale"]:
        argv += ["--scale", item]
    return argv


@pytest.mark.parametrize("config", CONFIGS, ids=[c.name.removesuffix(".config.json") for c in CONFIGS])
def test_the_report_over_the_committed_records_counts_every_episode_of_its_grid(config, tmp_path, monkeypatch,
                                                                                load_script, capsys):
    import cosim.learn.egos
    import cosim.runtime.world

    committed = json.loads(config.read_text())
    arguments = committed["arguments"]
    records = ROOT / arguments["out"]
    identity: dict[str, dict[str, str]] = {}
    for r in read_results(records):
        ident = {"data_hash": r.data_hash, "net_hash": r.net_hash}
        assert identity.setdefault(r.slot, ident) == ident, f"{records}: two data identities for {r.slot}"
    monkeypatch.setattr(cosim.learn.egos.EgoList, "data_dir", lambda self, slots: tmp_path)
    monkeypatch.setattr(cosim.runtime.world.World, "identity", lambda self, slot: identity[slot])

    out = tmp_path / "records.jsonl"
    shutil.copyfile(records, out)  # the report reads them; the committed file is never opened for append
    table = tmp_path / "table.md"
    table1 = load_script("table1")
    assert table1.main(_argv(arguments, out, table)) == 0
    capsys.readouterr()
    got = json.loads((tmp_path / "table.config.json").read_text())
    assert got["episodes_in_grid"] == committed["episodes_in_grid"]
    assert got["records_counted"] == committed["records_counted"] == committed["episodes_in_grid"]
    assert got["cells"] == committed["cells"]
    assert got["table_rows"] == committed["table_rows"]
    name = config.name.removesuffix(".config.json")
    md = TABLES / f"{'table1' if name == 'table1' else name}.md"
    assert table.read_text() == md.read_text()
