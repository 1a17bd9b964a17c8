"""cosim.eval.table_writers: one table as Markdown, CSV and LaTeX, all-'-' columns dropped, the config
JSON."""

from __future__ import annotations

import argparse
import csv
import io
import json

import pytest

from cosim.eval.table_writers import Table, config_path, drop_empty_columns, format_of, render, write_config

T = Table(("method", "traffic", "failure %", "note", "paper %"),
          (("cfm-pl", "replay", "88.9 ± 3.8", "-", "25.2 ± 3.0"), ("idm_x", "sumo", "6.7 ± 0.0", "-", "-")),
          ("l", "l", "r", "l", "l"))


def test_all_dash_columns_are_dropped_and_partly_dash_ones_kept():
    d = drop_empty_columns(T)
    assert d.header == ("method", "traffic", "failure %", "paper %") and d.align == ("l", "l", "r", "l")
    assert d.rows[1] == ("idm_x", "sumo", "6.7 ± 0.0", "-")
    assert "note" not in render(T, "md") and "note" in render(T, "md", drop_empty=False)


def test_markdown_csv_and_latex_of_one_table():
    md = render(T, "md").splitlines()
    assert md[:2] == ["| method | traffic | failure % | paper % |", "|---|---|---:|---|"]
    assert md[2] == "| cfm-pl | replay | 88.9 ± 3.8 | 25.2 ± 3.0 |"
    rows = list(csv.reader(io.StringIO(render(T, "csv"))))
    assert rows == [list(drop_empty_columns(T).header), *map(list, drop_empty_columns(T).rows)]
    tex = render(T, "latex")
    assert tex.startswith("\\begin{tabular}{llrl}\n\\toprule\n") and tex.rstrip().endswith("\\end{tabular}")
    body = [line for line in tex.splitlines() if line.endswith("\\\\")]
    assert len(body) == 3 and all(line.count(" & ") == 3 for line in body)  # 4 columns, as the spec says
    assert "88.9 $\\pm$ 3.8" in tex and "failure \\%" in tex and "idm\\_x" in tex


def test_format_by_flag_then_suffix():
    assert [format_of(p) for p in ("t.md", "t.csv", "t.TEX", "t.txt", None)] == ["md", "csv", "latex", "md",
                                                                                   "md"]
    assert format_of("t.md", "latex") == "latex"
    with pytest.raises(ValueError):
        format_of("t.md", "html")


def test_config_json_beside_the_table(tmp_path):
    args = argparse.Namespace(seeds="1,2", scale=["cfm-pl=3:150"], table=str(tmp_path / "t1.md"), quick=False)
    path = write_config(args.table, args, cells=[{"method": "idm", "seed": 1}], protocols=("strict",))
    assert path == config_path(args.table) == tmp_path / "t1.config.json"
    doc = json.loads(path.read_text())
    assert doc["arguments"] == {"quick": False, "scale": ["cfm-pl=3:150"], "seeds": "1,2",
                                "table": args.table}
    assert doc["cells"] == [{"method": "idm", "seed": 1}] and doc["protocols"] == ["strict"]
