"""``benchmarks/`` is a package run with ``python -m``: none of its modules edits ``sys.path``.

Read from the source with ``ast`` (nothing is imported): any call of a ``sys.path`` method
(``insert``, ``append``, ``extend``, …) and any assignment to ``sys.path`` or a slice of it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("benchmarks",)


def _is_sys_path(node: ast.AST) -> bool:
    return (
        isinstance(node, ast.Attribute)
        and node.attr == "path"
        and isinstance(node.value, ast.Name)
        and node.value.id == "sys"
    )


def _target_is_sys_path(target: ast.AST) -> bool:
    return _is_sys_path(target.value if isinstance(target, ast.Subscript) else target)


def path_edits(source: str) -> list[int]:
    """Line numbers of the statements of ``source`` that change ``sys.path``."""
    lines = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            if _is_sys_path(node.func.value):
                lines.append(node.lineno)
        elif isinstance(node, ast.Assign | ast.AugAssign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(_target_is_sys_path(t) for t in targets):
                lines.append(node.lineno)
    return sorted(lines)


@pytest.mark.parametrize(
    ("source", "lines"),
    [
        ("import sys\nsys.path.insert(0, 'x')\n", [2]),
        ("import sys\nsys.path[:0] = ['x']\n", [2]),
        ("import sys\nsys.path += ['x']\n", [2]),
        ("import sys\nsys.path = ['x']\n", [2]),
        ("import sys\nprint(sys.path[0])  # reading it is fine\n", []),
    ],
    ids=["insert", "slice", "augmented", "assigned", "read"],
)
def test_the_scan_finds_each_kind_of_edit(source: str, lines: list[int]) -> None:
    assert path_edits(source) == lines


def test_no_module_of_benchmarks_edits_sys_path() -> None:
    found = [
        f"{path.relative_to(ROOT)}:{line}"
        for folder in FOLDERS
        for path in sorted((ROOT / folder).rglob("*.py"))
        for line in path_edits(path.read_text())
    ]
    assert not found, "sys.path edited (import through the package instead): " + ", ".join(found)
