"""The package layout (DESIGN.md §3): no import cycle, ppuu never imports cosim or SUMO, the models do not
import the controllers, and one list of controllers.

The import graph is read from the source with `ast`, not by importing: every `import` and `from ...
import` anywhere in a module counts as an edge, at module level and inside functions alike (a late import
only hides a cycle from the interpreter, not from the reader), `if TYPE_CHECKING:` blocks included.  An
edge goes to the deepest module the statement names: `from ppuu.control import catalog` is an edge to
ppuu.control.catalog, `from ppuu.kinematics import DT` one to ppuu.kinematics; a package's
`__init__.py` is the package's own node.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cosim", "ppuu")
SUMO = ("libsumo", "traci", "sumolib")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imported(tree: ast.AST, module: str, is_package: bool) -> set[str]:
    """Every dotted name a module imports (absolute; for `from X import a`: X.a and X)."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                head = ".".join(base + ([node.module] if node.module else []))
            else:
                head = node.module or ""
            names.add(head)
            names.update(f"{head}.{a.name}" for a in node.names)
    return names


def _graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """-> (module -> the package modules it imports, module -> every top-level name it imports)."""
    mods = _modules()
    edges: dict[str, set[str]] = {}
    tops: dict[str, set[str]] = {}
    for mod, path in mods.items():
        names = _imported(ast.parse(path.read_text(), str(path)), mod, path.name == "__init__.py")
        tops[mod] = {n.split(".")[0] for n in names}
        targets = set()
        for n in names:
            parts = n.split(".")
            while parts and ".".join(parts) not in mods:
                parts.pop()
            if parts and ".".join(parts) != mod:
                targets.add(".".join(parts))
        edges[mod] = targets
    return edges, tops


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (its modules in order, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(edges.get(m, ())):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(edges):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_the_graph_sees_late_imports():
    edges, _ = _graph()
    # A function-level import (cosim.runtime.specs imports the catalog inside its validators) is an edge.
    assert "ppuu.control.catalog" in edges["cosim.runtime.specs"]
    assert {"ppuu.control.predictors", "ppuu.mpc"} <= edges["ppuu.control.dfm_km_mpc"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]


def test_no_import_cycle():
    edges, _ = _graph()
    cycle = _cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_ppuu_imports_no_cosim_and_no_sumo():
    _, tops = _graph()
    bad = {m: sorted(t & {"cosim", *SUMO}) for m, t in tops.items() if m.split(".")[0] == "ppuu"}
    assert {m: t for m, t in bad.items() if t} == {}


def test_models_do_not_import_the_controllers():
    edges, _ = _graph()
    bad = {m: sorted(t for t in ts if t.startswith("ppuu.control"))
           for m, ts in edges.items() if m.startswith("ppuu.models")}
    assert {m: t for m, t in bad.items() if t} == {}


def test_the_catalog_is_imported_by_no_controller():
    edges, _ = _graph()
    users = [m for m, ts in edges.items() if m.startswith("ppuu.control.") and "ppuu.control.catalog" in ts]
    assert users == []


def test_one_controller_list():
    """The controller names are written down once (ppuu.control.catalog); the policy names in a tuple
    anywhere else would be a second list that drifts."""
    listed = []
    for path in [*ROOT.joinpath("ppuu").rglob("*.py"), *ROOT.joinpath("cosim").rglob("*.py"),
                 *ROOT.joinpath("scripts").glob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Tuple | ast.List | ast.Set):
                words = {e.value for e in node.elts if isinstance(e, ast.Constant)}
                if {"cfm-pl", "cfm-km-pl", "dfm-km-pl"} <= words:
                    listed.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert listed == []


COSIM_LAYERS = ("errors", "version", "ngsim", "sim", "record", "runtime", "eval", "api", "learn", "bench",
                "cli")
"""cosim's parts in the order data flows (README, Layout): each imports only parts before it (or itself).
The NGSIM format first; the simulation (SUMO, network, traffic); recordings of SUMO traffic as NGSIM
files; running an episode; evaluating many; the one-call API; learning from the co-simulation; timings;
the commands."""


def test_cosim_parts_import_only_the_parts_before_them():
    edges, _ = _graph()
    rank = {part: i for i, part in enumerate(COSIM_LAYERS)}
    parts = {p.stem if p.is_file() else p.name for p in ROOT.joinpath("cosim").iterdir()
             if (p.suffix == ".py" and p.stem != "__init__") or p.joinpath("__init__.py").is_file()}
    assert parts == set(COSIM_LAYERS), "a new part of cosim needs its place in COSIM_LAYERS"
    upward = sorted(f"{m} -> {t}" for m, ts in edges.items() for t in ts
                    if m.count(".") and t.count(".") and m.split(".")[0] == t.split(".")[0] == "cosim"
                    and rank[t.split(".")[1]] > rank[m.split(".")[1]])
    assert upward == []
