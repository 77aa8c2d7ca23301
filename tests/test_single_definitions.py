"""Each shared constant of the wire and the settings is defined once, in one module, and every
other module imports it (read from the source with ``ast``)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = (ROOT / "geco", ROOT / "server" / "geco_server", ROOT / "client" / "geco_client")
#: Name -> the one module that defines it.
HOMES = {
    "PARAMETER_KEYS": "client/geco_client/wire.py",
    "MAX_SEED": "client/geco_client/wire.py",
    "BatchingMode": "server/geco_server/runtime/settings.py",
}


def definitions(name: str) -> list[str]:
    """Every module-level assignment of ``name``, as ``path:line``."""
    found = []
    for folder in FOLDERS:
        for path in sorted(folder.rglob("*.py")):
            if "proto" in path.relative_to(ROOT).parts:
                continue
            for node in ast.parse(path.read_text(), str(path)).body:
                targets: list[ast.expr] = []
                if isinstance(node, ast.Assign):
                    targets = node.targets
                elif isinstance(node, ast.AnnAssign):
                    targets = [node.target]
                if any(isinstance(t, ast.Name) and t.id == name for t in targets):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", sorted(HOMES))
def test_defined_once(name: str) -> None:
    found = definitions(name)
    assert [f.rpartition(":")[0] for f in found] == [HOMES[name]], found
