"""No import circles between the modules of the project's packages.

The graph is read from the source with ``ast``, so nothing is imported. An edge ``a -> b`` is
any statement of ``a`` that imports ``b``: at module level, under ``if TYPE_CHECKING:``, or
deferred inside a function (a deferred import only hides a circle, it does not remove it).
``from p import name`` points at the submodule ``p.name`` when there is one, else at ``p``.
A module's import of one of its own parent packages is no edge: importing ``a.b`` always
imports ``a`` first, so that import never decides an order. A circle is a strongly connected
component of more than one module, reported with the statements that close it.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Top-level package name -> its folder.
PACKAGES = {
    "geco": ROOT / "geco",
    "geco_server": ROOT / "server" / "geco_server",
    "geco_client": ROOT / "client" / "geco_client",
    "benchmarks": ROOT / "benchmarks",
    "recipes": ROOT / "recipes",
}
#: Generated protobuf code (``make proto``) is not ours to arrange.
GENERATED = ("geco_client.proto",)
#: Circles still to be broken, each closed only by imports under ``if TYPE_CHECKING:`` (one
#: module's annotations naming another's types). The test fails when a circle appears that
#: is not listed here, and when a listed one is gone (then delete its line).
KNOWN_CIRCLES: set[tuple[str, ...]] = set()


def modules() -> dict[str, Path]:
    """Every module of :data:`PACKAGES`, by dotted name (a package by its ``__init__``)."""
    found: dict[str, Path] = {}
    for name, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = [name, *path.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            dotted = ".".join(parts)
            if not dotted.startswith(GENERATED):
                found[dotted] = path
    return found


def _imports(tree: ast.Module) -> Iterator[ast.Import | ast.ImportFrom]:
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node


def _package_of(name: str, path: Path) -> str:
    return name if path.name == "__init__.py" else name.rpartition(".")[0]


def edges(known: dict[str, Path]) -> dict[str, dict[str, int]]:
    """``module -> {imported module: line of the first statement importing it}``."""
    graph: dict[str, dict[str, int]] = {}
    for name, path in known.items():
        out = graph.setdefault(name, {})
        for node in _imports(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                base = node.module or ""
                if node.level:
                    package = _package_of(name, path).split(".")
                    anchor = package[: len(package) - node.level + 1]
                    base = ".".join([*anchor, base] if base else anchor)
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    targets.append(sub if sub in known else base)
            for target in targets:
                # ``import a.b.c`` (or a name in it) resolves to the deepest known module.
                while target and target not in known:
                    target = target.rpartition(".")[0]
                if target and not name.startswith(target + "."):
                    out.setdefault(target, node.lineno)
    return graph


def circles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components that are circles (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in graph.get(node, {}):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1 or node in graph.get(node, {}):
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def describe(component: list[str], graph: dict[str, dict[str, int]]) -> str:
    members = set(component)
    lines = [
        f"  {a} -> {b} (line {line})"
        for a in component
        for b, line in sorted(graph[a].items())
        if b in members
    ]
    return " <-> ".join(component) + "\n" + "\n".join(lines)


@pytest.mark.timeout(60)
def test_the_graph_sees_every_package() -> None:
    known = modules()
    for package in ("geco", "geco_server", "geco_client", "benchmarks"):
        assert package in known, f"{package}/__init__.py is missing"
    graph = edges(known)
    # A sanity check of the reader: the server's entry point imports its settings.
    assert "geco_server.runtime.settings" in graph["geco_server.main"]


@pytest.mark.timeout(60)
def test_no_import_circles() -> None:
    graph = edges(modules())
    found = {tuple(c): c for c in circles(graph)}
    new = [c for key, c in found.items() if key not in KNOWN_CIRCLES]
    assert not new, "import circles:\n" + "\n".join(describe(c, graph) for c in new)
    gone = KNOWN_CIRCLES - set(found)
    assert not gone, f"no longer circles; delete them from KNOWN_CIRCLES: {sorted(gone)}"


@pytest.mark.timeout(60)
def test_a_circle_is_found(tmp_path: Path) -> None:
    """The check itself: two modules importing each other are a circle, also when one of the
    imports is deferred; a module importing its own package is not."""
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("from pkg.c import f\n")
    (package / "a.py").write_text("from pkg import b\n")
    (package / "b.py").write_text("def g():\n    from . import a\n")
    (package / "c.py").write_text("import pkg\n\ndef f():\n    from pkg import a\n")
    known = {
        "pkg": package / "__init__.py",
        **{f"pkg.{m}": package / f"{m}.py" for m in "abc"},
    }
    assert circles(edges(known)) == [["pkg.a", "pkg.b"]]


@pytest.mark.timeout(60)
def test_recipes_import_no_benchmark() -> None:
    """``recipes/`` builds the bundled models; a benchmark may use a recipe, never the reverse,
    so that rebuilding a model runs no measuring code."""
    graph = edges(modules())
    wrong = {
        (module, target, line)
        for module, targets in graph.items()
        if module.startswith("recipes")
        for target, line in targets.items()
        if target.startswith("benchmarks")
    }
    assert not wrong, wrong
