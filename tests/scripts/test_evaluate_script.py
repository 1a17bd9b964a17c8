"""scripts/evaluate.py: a small grid of methods and traffic modes gives records and a table."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_evaluate_writes_records_and_a_table(slot_dir, tmp_path):
    out, table = tmp_path / "r.jsonl", tmp_path / "table.md"
    cmd = [sys.executable, str(ROOT / "scripts" / "evaluate.py"), "--data", str(slot_dir),
           "--slots", "0500-0515", "--episodes", "1", "--methods", "expert,idm",
           "--traffic", "replay,sumo", "--out", str(out), "--table", str(table)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    records = [json.loads(line) for line in out.read_text().splitlines()]
    # The expert needs the log: it runs in replay only.
    assert sorted((r["controller"], r["traffic"]) for r in records) == [
        ("expert", "replay"), ("idm", "replay"), ("idm", "sumo")]
    text = table.read_text()
    # predictor, options and sumo are '-' in every row: left out; the rates carry their Wilson intervals.
    assert text.startswith("| controller | traffic | episodes | success % | success 95 % CI | collision % |")
    assert text.count("\n") == 5 and "| expert | replay | 1 | 100.0 | [20.7, 100.0] |" in text
    assert json.loads((tmp_path / "table.config.json").read_text())["arguments"]["methods"] == "expert,idm"
    # --report: the same rows from the records alone, here as CSV (by the suffix).
    csv_path = tmp_path / "table.csv"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), "--out", str(out),
                           "--report",
                           "--table", str(csv_path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.reader(csv_path.open()))
    assert rows[0][:3] == ["controller", "traffic", "episodes"] and len(rows) == 4
