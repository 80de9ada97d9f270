"""No import cycles between the modules of ``gassidy_core`` and ``app``.

The graph is built from the source with :mod:`ast` (nothing is imported): one node per
module (a package is its ``__init__.py``), one edge per ``import x.y`` / ``from x import
y`` naming another module of the two packages. ``from pkg import sub`` where ``sub`` is a
module is an edge to ``pkg.sub``, not to ``pkg``; the implicit import of a module's
parent packages is no edge (every submodule has it, and a cycle needs the parent to
import the child's names back, which is then an edge of its own). Relative imports are
resolved against the importing module; ``importlib.import_module`` / ``__import__`` calls
are not seen.

Two graphs, each must be acyclic:

- module level: the imports that run when a module is first imported (including those in
  ``try`` / ``with`` / ``if`` blocks and class bodies). Imports inside functions and
  methods and under ``if TYPE_CHECKING:`` are ignored here: they do not run at import
  time. A cycle in this graph makes the result depend on which module a program imports
  first.
- every import, those inside functions and under ``if TYPE_CHECKING:`` too: a lazy or
  annotation-only import that closes a cycle hides a dependency both ways (the viewer and
  its panels, the registry and the downloader each needed the other that way). Two
  modules that need each other are one module, or share a third (a small module, or a
  ``typing.Protocol`` that one takes instead of the other's class).
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gassidy_core", "app")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _targets(node: ast.Import | ast.ImportFrom, module: str, is_package: bool, known: set[str]) -> set[str]:
    """The known modules one import statement names."""

    def known_prefix(name: str) -> str | None:
        parts = name.split(".")
        while parts and ".".join(parts) not in known:
            parts.pop()
        return ".".join(parts) or None

    if isinstance(node, ast.Import):
        found = {known_prefix(a.name) for a in node.names}
    else:
        if node.level:
            base = module.split(".") if is_package else module.split(".")[:-1]
            base = base[:len(base) - (node.level - 1)]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        found = set()
        for alias in node.names:
            sub = f"{source}.{alias.name}"
            # `from pkg import sub` names the submodule; `from mod import name`, the module
            found.add(sub if sub in known else known_prefix(source))
    found.discard(None)
    found.discard(module)
    return found  # type: ignore[return-value]


def _imports(tree: ast.Module, module: str, is_package: bool, known: set[str], *, every: bool) -> set[str]:
    deps: set[str] = set()

    def visit(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                deps.update(_targets(node, module, is_package, known))
            elif isinstance(node, ast.If):
                if every or not _is_type_checking(node.test):
                    visit(node.body)
                visit(node.orelse)
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if every:
                    visit(node.body)
            elif isinstance(node, ast.ClassDef):
                visit(node.body)
            elif isinstance(node, (ast.Try, getattr(ast, "TryStar", ast.Try))):
                visit(node.body)
                for handler in node.handlers:
                    visit(handler.body)
                visit(node.orelse)
                visit(node.finalbody)
            elif isinstance(node, (ast.With, ast.AsyncWith, ast.For, ast.AsyncFor, ast.While)):
                visit(node.body)
                visit(getattr(node, "orelse", []))
            elif isinstance(node, ast.Match):
                for case in node.cases:
                    visit(case.body)

    visit(tree.body)
    return deps


def import_graph(*, every: bool) -> dict[str, set[str]]:
    """{module: the package modules it imports}: at module level, or with ``every`` also
    inside functions and under ``if TYPE_CHECKING:``."""
    modules = _modules()
    known = set(modules)
    return {name: _imports(ast.parse(path.read_text(), str(path)), name, path.name == "__init__.py", known,
                           every=every)
            for name, path in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (as a path a -> b -> ... -> a) per strongly connected component of more
    than one module, found with Tarjan's algorithm (iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.add(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        components.append(comp)
    return [_cycle_in(comp, graph) for comp in components]


def _cycle_in(comp: set[str], graph: dict[str, set[str]]) -> list[str]:
    """A shortest cycle through the component's first module (breadth-first)."""
    start = min(comp)
    parent: dict[str, str] = {start: start}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & comp):
                if w == start:                 # v's path back to start, then the edge home
                    path = [v]
                    while path[-1] != start:
                        path.append(parent[path[-1]])
                    return [*reversed(path), start]
                if w not in parent:
                    parent[w] = v
                    nxt.append(w)
        frontier = nxt
    return sorted(comp)  # pragma: no cover - a component always has a cycle


def _report(found: list[list[str]]) -> str:
    return "\n".join(" -> ".join(c) for c in found)


def test_the_graph_sees_the_packages_and_their_imports():
    graph = import_graph(every=True)
    assert {"gassidy_core", "gassidy_core.data.registry", "app.cli", "app.viewer.live"} <= set(graph)
    assert "app.viewer.panels" in graph["app.viewer.live"]
    assert "gassidy_core.data.registry" in graph["gassidy_core.data.download"]
    # `from gassidy_core.data.synthetic import layout, motion`: the submodules, not the package
    seq = graph["gassidy_core.data.synthetic.sequence"]
    assert {"gassidy_core.data.synthetic.layout", "gassidy_core.data.synthetic.motion"} <= seq
    assert "gassidy_core.data.synthetic" not in seq


def test_cycle_finder_names_each_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a", "e"}, "e": {"d"}, "f": set(), "g": {"g"}}
    assert sorted(cycles(graph)) == [["a", "b", "c", "a"], ["d", "e", "d"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_lazy_and_type_only_imports_count_only_in_the_full_graph(tmp_path, monkeypatch):
    pkg = tmp_path / "app"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from app.b import B\n")
    (pkg / "b.py").write_text("def f():\n    from . import a\n    return a\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    monkeypatch.setattr(sys.modules[__name__], "PACKAGES", ("app",))
    assert import_graph(every=False) == {"app": set(), "app.a": set(), "app.b": set()}
    assert import_graph(every=True) == {"app": set(), "app.a": {"app.b"}, "app.b": {"app.a"}}
    assert cycles(import_graph(every=True)) == [["app.a", "app.b", "app.a"]]


@pytest.mark.parametrize("every", [False, True], ids=["module-level", "every-import"])
def test_no_import_cycles(every):
    found = cycles(import_graph(every=every))
    assert not found, "import cycles (break each with a third module or a Protocol):\n" + _report(found)
