"""The packages' import graph has no cycle, and crowd_bench's modules import only their own layer or lower ones.

The graph is read from the source with ``ast``: every ``import`` and ``from ... import`` counts, at module
level, inside functions and under ``if TYPE_CHECKING:`` alike. ``from a.b import c`` is an edge to ``a.b.c``
where that is a module, else to ``a.b``; an import of another package's module is also an edge to that
package's ``__init__`` modules on the way (they run first). A module's own parent packages are not edges
(Python has them half-initialised already when the module runs).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("crowd_bench", "crowd_gym", "agents", "safety_filter")
"""Every package of the project: the graph spans them all, so that a cycle through another package shows."""

CROWD_BENCH_LAYERS: dict[str, int] = {
    **dict.fromkeys(("schema", "seeds", "toml_file", "paper", "profiles", "methods", "records", "fixed_beta"), 0),
    **dict.fromkeys(("freeze", "runner", "vector_runner", "engine", "store", "harness"), 1),
    **dict.fromkeys(("metrics", "reports", "experiments"), 2),
    **dict.fromkeys(("cli", "sweep", "benchmark", "evaluate", "train", "render", "demo"), 3),
}
"""crowd_bench's layers (spec 0 -> run 1 -> report 2 -> cli 3), as its package docstring lists them."""


def modules(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Dotted module name -> source file of every module of ``packages`` under ``root``."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imported(node: ast.AST, package: str, known: dict[str, Path]) -> list[str]:
    """Dotted names an import node brings in (relative imports resolved against ``package``)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    base = node.module or ""
    if node.level:
        parts = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join([*parts, base] if base else parts)
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is a known module (None: not a project module)."""
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> dict[str, set[str]]:
    """Module -> the project modules it imports (see the module docstring for what counts)."""
    known = modules(root, packages)
    graph: dict[str, set[str]] = {name: set() for name in known}
    for name, path in known.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            for target in _imported(node, package, known):
                found = _resolve(target, known)
                if found is None:
                    continue
                parts = found.split(".")
                for end in range(1, len(parts) + 1):
                    ancestor = ".".join(parts[:end])
                    if ancestor in known and ancestor != name and not name.startswith(ancestor + "."):
                        graph[name].add(ancestor)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (each holds an import cycle), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def _edges_within(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    return [f"{a} -> {b}" for a in component for b in sorted(graph[a]) if b in component]


@pytest.mark.parametrize("package", ["crowd_bench", "crowd_gym", "agents", "safety_filter"])
def test_no_import_cycle(package):
    graph = import_graph()
    assert any(name.startswith(package + ".") for name in graph)
    bad = [c for c in cycles(graph) if any(m == package or m.startswith(package + ".") for m in c)]
    assert not bad, "import cycles: " + "; ".join(", ".join(_edges_within(graph, c)) for c in bad)


def test_the_graph_sees_function_level_and_type_checking_imports(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.b import x\n")
    (pkg / "b.py").write_text("def f():\n    from pkg import a\n    return a\nx = 1\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .d import D\n")
    (pkg / "d.py").write_text("import pkg.c\nclass D: ...\n")
    (pkg / "e.py").write_text("import pkg.a\n")
    graph = import_graph(tmp_path, ("pkg",))
    assert graph["pkg.e"] == {"pkg.a"}  # the own package's __init__ is not an edge
    assert cycles(graph) == [["pkg.a", "pkg.b"], ["pkg.c", "pkg.d"]]


def test_crowd_bench_layers_import_downward_only():
    graph = import_graph()
    bench = sorted(m for m in graph if m.startswith("crowd_bench."))
    assert sorted(f"crowd_bench.{m}" for m in CROWD_BENCH_LAYERS) == bench, "every module has a layer"
    upward = [
        f"{m} (layer {CROWD_BENCH_LAYERS[m[12:]]}) -> {t} (layer {CROWD_BENCH_LAYERS[t[12:]]})"
        for m in bench for t in sorted(graph[m])
        if t.startswith("crowd_bench.") and CROWD_BENCH_LAYERS[t[12:]] > CROWD_BENCH_LAYERS[m[12:]]
    ]
    assert not upward, upward


def test_the_layers_are_the_documented_ones():
    import crowd_bench

    doc = " ".join(crowd_bench.__doc__.split())
    for layer, name in enumerate(("spec", "run", "report", "cli")):
        members = sorted(m for m, n in CROWD_BENCH_LAYERS.items() if n == layer)
        line = next((part for part in doc.split("* ") if part.startswith(f"{name}:")), "")
        assert sorted(w.strip("`,.;()") for w in line.split() if w.startswith("``")) == members, (name, line)
