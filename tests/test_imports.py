"""The import graph of trnet (``trnet/`` and ``adapters/``, installed as ``trnet.adapters``), read
statically with ``ast``: no cycles, benchmarks out of the library, no import of a module that is
not there (an old path that only ``trnet._compat`` forwards, or a typo).

Every ``import`` and ``from ... import`` counts, at module level and inside functions (a
function-level import that closes a cycle only moves the failure to the first call), except those
under ``if TYPE_CHECKING:``, which never run. Relative imports are resolved. ``from pkg import
name`` is an edge to ``pkg.name`` where that is a module, else to ``pkg``. A package's
``__init__`` importing its own submodules is the normal layout; a submodule importing from an
ancestor package's ``__init__`` (``from trnet import __version__`` in ``trnet.cli.commands``) is
an edge like any other, and it closes a cycle with the ancestor's own imports: such code imports
from the defining module (``trnet._version``) instead.
"""

from __future__ import annotations

import ast
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"trnet": REPO / "trnet", "trnet.adapters": REPO / "adapters"}


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    file: str
    line: int  # 0: not an import, the package holding its submodule

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line else "the package holds it"
        return f"{self.source} -> {self.target} ({where})"


def module_files() -> dict[str, Path]:
    """Module name -> file, for every ``.py`` below the roots (packages by their ``__init__``)."""
    out = {}
    for prefix, root in ROOTS.items():
        for path in sorted(root.rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([prefix, *parts])] = path
    return out


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes under ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``)."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            t = node.test
            name = t.id if isinstance(t, ast.Name) else t.attr if isinstance(
                t, ast.Attribute) else None
            if name == "TYPE_CHECKING":
                for child in node.body:
                    skip.update(id(n) for n in ast.walk(child))
    return skip


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, int]]:
    """``(imported module, line)`` for every import in the file of module ``name``: absolute
    names, relative ones resolved, ``from pkg import sub`` as ``pkg.sub`` where that is a
    module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = _type_checking_nodes(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            for alias in node.names:
                sub = f"{module}.{alias.name}"
                out.append((sub if sub in modules else module, node.lineno))
    return out


def internal(module: str) -> bool:
    return module == "trnet" or module.startswith("trnet.")


def import_graph() -> tuple[dict[str, list[Edge]], list[Edge]]:
    """``(edges by source module, imports of trnet modules that do not exist)``. Besides the
    imports, every package has an edge to each of its own submodules (line 0: it holds them),
    so that an import of an ancestor package from below closes a cycle."""
    modules = module_files()
    graph: dict[str, list[Edge]] = {m: [] for m in modules}
    missing = []
    for name, path in modules.items():
        rel = str(path.relative_to(REPO))
        parent = name.rpartition(".")[0]
        if parent in modules:
            graph[parent].append(Edge(parent, name, str(modules[parent].relative_to(REPO)), 0))
        for target, line in imports_of(name, path, modules):
            if not internal(target):
                continue
            edge = Edge(name, target, rel, line)
            if target not in modules:
                missing.append(edge)
            elif target != name:
                graph[name].append(edge)
    return graph, missing


def strongly_connected(graph: dict[str, list[Edge]]) -> list[list[str]]:
    """Tarjan's components (iterative), those with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    for root in graph:
        if root in index:
            continue
        work = [(root, 0)]
        while work:
            v, i = work.pop()
            if i == 0:
                index[v] = low[v] = len(index)
                stack.append(v)
                on_stack.add(v)
            targets = [e.target for e in graph[v]]
            if i < len(targets):
                work.append((v, i + 1))
                w = targets[i]
                if w not in index:
                    work.append((w, 0))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[v])
    return out


def shortest_path(graph: dict[str, list[Edge]], start: str, end: str,
                  within: set[str]) -> list[Edge]:
    """The shortest chain of edges from ``start`` to ``end`` inside ``within`` (``[]`` when
    ``start == end``)."""
    prev: dict[str, Edge] = {}
    queue = deque([start])
    seen = {start}
    while queue and end not in seen:
        v = queue.popleft()
        for e in graph[v]:
            if e.target in within and e.target not in seen:
                seen.add(e.target)
                prev[e.target] = e
                queue.append(e.target)
    if end not in seen:
        raise AssertionError(f"no path from {start} to {end}")
    chain: list[Edge] = []
    while end != start:
        chain.insert(0, prev[end])
        end = chain[0].source
    return chain


def upward(e: Edge) -> bool:
    """An import of one of the importing module's own ancestor packages."""
    return e.line > 0 and e.source.startswith(e.target + ".")


def cycles(graph: dict[str, list[Edge]]) -> list[list[Edge]]:
    """For each component, the shortest cycle through each of its imports, the imports of an
    ancestor package first; a cycle is left out when its imports are all on cycles listed
    already, or when it runs through an ancestor import listed already (removing that import
    breaks it too)."""
    out = []
    for comp in strongly_connected(graph):
        within = set(comp)
        edges = sorted((e for m in comp for e in graph[m] if e.line and e.target in within),
                       key=lambda e: (not upward(e), e.file, e.line))
        listed: set[Edge] = set()
        for e in edges:
            if e in listed:
                continue
            chain = [e] + shortest_path(graph, e.target, e.source, within)
            imports = [x for x in chain if x.line]
            if not any(upward(x) and x in listed for x in imports):
                out.append(chain)
            listed.update(imports)
    return out


def describe(chain: list[Edge]) -> str:
    return " -> ".join([chain[0].source] + [e.target for e in chain]) + "\n" + "\n".join(
        f"    {e}" for e in chain)


GRAPH, MISSING = import_graph()


# --- the checker itself, on small graphs ---------------------------------------------------------
def _graph(pairs: list[tuple[str, str]]) -> dict[str, list[Edge]]:
    g: dict[str, list[Edge]] = {}
    for a, b in pairs:
        g.setdefault(a, []).append(Edge(a, b, "x.py", 1))
        g.setdefault(b, [])
    return g


def test_the_cycle_finder_on_small_graphs():
    assert cycles(_graph([("a", "b"), ("b", "c"), ("a", "c")])) == []
    found = cycles(_graph([("a", "b"), ("b", "c"), ("c", "a"), ("c", "d"), ("d", "e"),
                           ("e", "d")]))
    assert sorted(sorted(e.source for e in c) for c in found) == [["a", "b", "c"], ["d", "e"]]
    for chain in found:  # each chain is connected and closed
        assert all(x.target == y.source for x, y in zip(chain, chain[1:]))
        assert chain[-1].target == chain[0].source


def test_imports_are_resolved_like_python(tmp_path):
    pkg = tmp_path / "trnet"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from trnet._v import v\n")
    (pkg / "_v.py").write_text("v = 1\n")
    (pkg / "sub" / "__init__.py").write_text("from . import mod\nfrom .mod import f\n")
    (pkg / "sub" / "mod.py").write_text(
        "from typing import TYPE_CHECKING\nfrom .. import _v, v\nfrom ..sub import mod\n"
        "if TYPE_CHECKING:\n    import trnet.never\n"
        "def f():\n    import trnet.sub.other as o\n    from trnet import v\n")
    (pkg / "sub" / "other.py").write_text("")
    modules = {"trnet": pkg / "__init__.py", "trnet._v": pkg / "_v.py",
               "trnet.sub": pkg / "sub" / "__init__.py", "trnet.sub.mod": pkg / "sub" / "mod.py",
               "trnet.sub.other": pkg / "sub" / "other.py"}
    assert [m for m, _ in imports_of("trnet.sub", modules["trnet.sub"], modules)] == [
        "trnet.sub.mod", "trnet.sub.mod"]
    got = sorted(m for m, _ in imports_of("trnet.sub.mod", modules["trnet.sub.mod"], modules))
    assert got == ["trnet", "trnet", "trnet._v", "trnet.sub.mod", "trnet.sub.other", "typing"]


# --- the package ---------------------------------------------------------------------------------
def test_the_graph_covers_the_whole_package():
    assert {"trnet", "trnet.cli.commands", "trnet.adapters.hivt.model",
            "trnet.bench.suite"} <= set(GRAPH)
    assert any(e.target == "trnet.model.trnet" for e in GRAPH["trnet"])


def test_no_import_cycles():
    found = cycles(GRAPH)
    if found:
        pytest.fail("import cycles (each chain, then the import lines that make it):\n"
                    + "\n".join(describe(c) for c in found), pytrace=False)


def test_nothing_in_the_library_imports_the_benchmarks():
    allowed = ("trnet.bench", "trnet.cli")
    bad = [e for edges in GRAPH.values() for e in edges
           if e.line and (e.target == "trnet.bench" or e.target.startswith("trnet.bench."))
           and not any(e.source == a or e.source.startswith(a + ".") for a in allowed)]
    if bad:
        pytest.fail("the library imports trnet.bench:\n" + "\n".join(map(str, bad)),
                    pytrace=False)


def test_every_internal_import_names_a_module_that_is_there():
    """Not an old path (which only trnet._compat forwards, with a warning), nor a typo."""
    if MISSING:
        pytest.fail("imports of trnet modules that are not in trnet/ or adapters/:\n"
                    + "\n".join(map(str, MISSING)), pytrace=False)
