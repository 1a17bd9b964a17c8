"""One table, three files: Markdown, CSV and LaTeX writers of a header and rows of cell strings, and the
run's config beside them.

A table is a `Table` (column names, rows of strings, per-column alignment).  `render(table, fmt)` writes
it as `md` (GitHub Markdown), `csv` (RFC 4180, `csv` module, one header row) or `latex` (a booktabs
`tabular`, special characters escaped, ± as `$\\pm$`).  Columns that are '-' in every row are dropped
first (`drop_empty_columns`): a column no row has a value for says nothing.  `format_of(path, fmt)`
picks the format: --format when given, else the --table file's suffix (.csv -> csv, .tex -> latex,
anything else -> md).  `write_config` saves the run's parsed arguments and grid as JSON beside the table
(TABLE.config.json).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

FORMATS = ("md", "csv", "latex")
SUFFIX_FORMAT = {".md": "md", ".csv": "csv", ".tex": "latex"}
EMPTY = "-"
"""A cell without a value."""


@dataclass(frozen=True)
class Table:
    """Column names, rows of cell strings (each as long as `header`) and per-column alignment ('l' or
    'r')."""

    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    align: tuple[str, ...]

    def __post_init__(self):
        if len(self.align) != len(self.header) or any(len(r) != len(self.header) for r in self.rows):
            raise ValueError("Table: every row and the alignment must have one entry per column")


def drop_empty_columns(table: Table) -> Table:
    """`table` without the columns that are '-' (or empty) in every row (none dropped from a table of no
    rows)."""
    if not table.rows:
        return table
    keep = [j for j in range(len(table.header)) if any(r[j] not in (EMPTY, "") for r in table.rows)]
    return replace(table, header=tuple(table.header[j] for j in keep),
                   rows=tuple(tuple(r[j] for j in keep) for r in table.rows),
                   align=tuple(table.align[j] for j in keep))


def format_of(path: str | Path | None, fmt: str | None = None) -> str:
    """The output format: `fmt` (--format) when given, else by the file's suffix, else Markdown."""
    if fmt:
        if fmt not in FORMATS:
            raise ValueError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
        return fmt
    return SUFFIX_FORMAT.get(Path(path).suffix.lower(), "md") if path else "md"


def markdown(table: Table) -> str:
    """GitHub Markdown, a line per row, ending in a newline."""
    rule = "|" + "".join("---:|" if a == "r" else "---|" for a in table.align)
    lines = ["| " + " | ".join(table.header) + " |", rule]
    lines += ["| " + " | ".join(r) + " |" for r in table.rows]
    return "\n".join(lines) + "\n"


def csv_text(table: Table) -> str:
    """CSV: the header row, then the rows (cells as shown in the Markdown table)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(table.header)
    w.writerows(table.rows)
    return buf.getvalue()


_LATEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
          "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
          "±": r"$\pm$", "≤": r"$\leq$", "×": r"$\times$", "–": "--"}


def latex_escape(text: str) -> str:
    """`text` with LaTeX's special characters escaped (and ±, ≤, × as math)."""
    return "".join(_LATEX.get(ch, ch) for ch in text)


def latex(table: Table) -> str:
    """A booktabs `tabular` (needs \\usepackage{booktabs}), one row per line."""
    lines = [r"\begin{tabular}{" + "".join(table.align) + "}", r"\toprule",
             " & ".join(latex_escape(h) for h in table.header) + r" \\", r"\midrule"]
    lines += [" & ".join(latex_escape(c) for c in r) + r" \\" for r in table.rows]
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def render(table: Table, fmt: str = "md", drop_empty: bool = True) -> str:
    """`table` as text in `fmt` (md, csv or latex), all-'-' columns dropped unless drop_empty=False."""
    if drop_empty:
        table = drop_empty_columns(table)
    writers = {"md": markdown, "csv": csv_text, "latex": latex}
    if fmt not in writers:
        raise ValueError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
    return writers[fmt](table)


def config_path(table_path: str | Path) -> Path:
    """Where the config of a table goes: TABLE.config.json beside it (t1.md -> t1.config.json)."""
    p = Path(table_path)
    return p.with_name(p.stem + ".config.json")


def write_config(table_path: str | Path, args, **grid) -> Path:
    """Save the run's parsed arguments (`vars(args)`) and `grid` (JSON-able values) as
    TABLE.config.json; -> its path."""
    doc = {"arguments": {k: _jsonable(v) for k, v in sorted(vars(args).items())},
           **{k: _jsonable(v) for k, v in grid.items()}}
    path = config_path(table_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1, sort_keys=False) + "\n")
    return path


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, set, frozenset)):
        return [_jsonable(x) for x in (sorted(v) if isinstance(v, (set, frozenset)) else v)]
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if hasattr(v, "__dataclass_fields__"):
        from dataclasses import asdict

        return _jsonable(asdict(v))
    return str(v)


def write_table(path: str | Path, text: str) -> None:
    """Write a rendered table, making its directory."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text)


def rows_as_str(rows: Sequence[Sequence[object]]) -> tuple[tuple[str, ...], ...]:
    """Rows with every cell a string (empty -> '-')."""
    return tuple(tuple(str(c) if str(c) != "" else EMPTY for c in r) for r in rows)
