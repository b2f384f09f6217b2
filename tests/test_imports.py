"""The import graph of ``src/metarelabel`` has no cycle, and the layering rules hold.

The graph is read from the source with ``ast`` (nothing is imported): an edge ``a -> b`` for every ``import b`` /
``from b import x`` anywhere in module ``a`` (function-level imports too; only ``if TYPE_CHECKING:`` blocks are
skipped). Importing ``pkg.sub`` from outside ``pkg`` also runs ``pkg/__init__.py``, so it adds the edge
``a -> pkg`` as well; the root package ``metarelabel`` (a facade that imports the API) is left out of that rule,
since every module lives inside it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
ROOT = "metarelabel"


def module_names() -> dict[str, Path]:
    out = {}
    for path in (SRC / ROOT).rglob("*.py"):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def imported(path: Path, name: str, is_package: bool) -> set[str]:
    """Absolute names of the modules ``path`` imports (relative imports resolved)."""
    found: set[str] = set()

    def visit(nodes: list[ast.stmt] | list[ast.AST]) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and _is_type_checking(node):
                visit(node.orelse)
                continue
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split(".") if is_package else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                found.add(mod)
                found.update(f"{mod}.{a.name}" for a in node.names)  # `from pkg import submodule`
            visit(list(ast.iter_child_nodes(node)))

    visit(ast.parse(path.read_text()).body)
    return found


def import_graph() -> dict[str, set[str]]:
    mods = module_names()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, path in mods.items():
        for target in imported(path, m, path.name == "__init__.py"):
            if target not in mods or target == m:
                continue
            graph[m].add(target)
            # the packages above the target that `m` is not inside run their __init__ too
            parts = target.split(".")
            for i in range(2, len(parts)):
                pkg = ".".join(parts[:i])
                if pkg in mods and not (m == pkg or m.startswith(pkg + ".")):
                    graph[m].add(pkg)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def test_the_checker_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_function_level_and_package_imports():
    g = import_graph()
    assert "metarelabel.experiments.plot" in g["metarelabel.train"], "function-level import"
    assert "metarelabel.config" in g["metarelabel.relabel.htr_ec"], "config/__init__ runs on config.schema import"


def test_no_import_cycle_in_src():
    found = cycles(import_graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize(
    ("module", "forbidden"),
    [
        # foundations import nothing above them
        ("metarelabel.config.schema", "metarelabel."),
        ("metarelabel.data.types", "metarelabel."),
        ("metarelabel.envs.base", "metarelabel."),
        # the registry imports agents and strategies, never the other way
        ("metarelabel.relabel.base", "metarelabel.algorithms"),
        ("metarelabel.agents.pearl", "metarelabel.algorithms"),
        # sweeps name their points without the report module
        ("metarelabel.experiments.sweep", "metarelabel.experiments.report"),
    ],
)
def test_layering(module, forbidden):
    g = import_graph()
    bad = sorted(t for t in g[module] if t.startswith(forbidden))
    assert not bad, f"{module} imports {bad}"
