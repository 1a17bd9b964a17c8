"""scripts/reproduce_records.py: committed records rerun and compared (the check that a refactor or a
speed-up left results unchanged)."""

from __future__ import annotations

import json


def test_reruns_reproduce_records_and_a_changed_record_is_a_diff(load_script, slot_dir, tmp_path):
    run_cosim = load_script("run_cosim")
    records = tmp_path / "r.jsonl"
    assert run_cosim.main(["--data", str(slot_dir), "--controller", "idm", "--episodes", "2", "--max-steps",
                           "60", "--out", str(records), "--quiet"]) == 0
    rep = load_script("reproduce_records")
    out = tmp_path / "rep.json"
    assert rep.main([str(records), "--data", str(slot_dir), "--episodes", "2", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["records"]
    assert len(rows) == 2 and all(r["reproduced"] for r in rows)
    # A record whose distance is off by a millimetre is not reproduced: exit 1, listed.
    lines = records.read_text().splitlines()
    first = json.loads(lines[0])
    first["distance_m"] += 1e-3
    tampered = tmp_path / "t.jsonl"
    tampered.write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    assert rep.main([str(tampered), "--data", str(slot_dir), "--episodes", "2", "--json", str(out)]) == 1
    assert [r["reproduced"] for r in json.loads(out.read_text())["records"]].count(False) == 1
    assert rep.main([str(tmp_path / "missing.jsonl")]) == 2
