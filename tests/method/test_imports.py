"""Import boundaries: the method library (geco/) never imports the server, and importing the
server or the policy does not drag in training.

``tqdm`` and ``torch.distributed`` come with ``import torch`` itself (``torch.hub`` imports
tqdm when it is installed), so for them the check is that geco and the server add nothing
beyond what torch brings.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GECO = ROOT / "geco"
SERVER_PACKAGE = "geco_server"
#: Calls that import a module named by a string.
IMPORT_CALLS = {"import_module", "__import__", "find_spec", "find_loader"}
#: Modules of training that a server process has no use for.
TRAINING_MODULES = ["geco.training", "geco.finetune", "geco.sim", "geco.cli"]
#: Modules ``import torch`` loads itself: geco and the server may not be what loads them.
TORCH_BROUGHT = ["tqdm", "torch.distributed"]


def _is_server(module: str) -> bool:
    return module == SERVER_PACKAGE or module.startswith(SERVER_PACKAGE + ".")


def _call_name(func: ast.expr) -> str:
    if isinstance(func, ast.Attribute):
        return func.attr
    if isinstance(func, ast.Name):
        return func.id
    return ""


def server_imports(path: Path) -> list[str]:
    """``line: what`` of every import of geco_server in ``path``: ``import``, ``from … import``
    and ``importlib.import_module("geco_server…")`` (or ``__import__``, ``find_spec``)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [f"{node.lineno}: import {a.name}" for a in node.names if _is_server(a.name)]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if _is_server(node.module):
                found.append(f"{node.lineno}: from {node.module} import ...")
        elif isinstance(node, ast.Call) and _call_name(node.func) in IMPORT_CALLS and node.args:
            first = node.args[0]
            if (
                isinstance(first, ast.Constant)
                and isinstance(first.value, str)
                and _is_server(first.value)
            ):
                found.append(f"{node.lineno}: {_call_name(node.func)}({first.value!r})")
    return found


def test_the_scan_finds_every_form(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import geco_server\n"
        "import os, geco_server.main as m\n"
        "from geco_server.runtime import settings\n"
        "def f():\n"
        "    import importlib\n"
        "    importlib.import_module('geco_server.main')\n"
        "    __import__('geco_server')\n"
        "from geco_serverless import x\n"  # another package: not the server
        "from . import geco_server\n"  # relative: geco.geco_server, not the server
    )
    assert len(server_imports(probe)) == 5


def test_geco_imports_nothing_of_the_server() -> None:
    files = sorted(GECO.rglob("*.py"))
    assert GECO / "cli.py" in files and len(files) > 20
    offenders = {str(p.relative_to(ROOT)): server_imports(p) for p in files}
    assert {p: found for p, found in offenders.items() if found} == {}


def _loaded_by(statement: str) -> set[str]:
    """The modules in ``sys.modules`` after ``statement`` in a fresh interpreter."""
    code = f"import json, sys\n{statement}\nprint(json.dumps(sorted(sys.modules)))"
    paths = [str(ROOT), str(ROOT / "server"), str(ROOT / "client")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
    run = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120
    )
    assert run.returncode == 0, run.stderr
    return set(json.loads(run.stdout.strip().splitlines()[-1]))


@pytest.fixture(scope="module")
def torch_modules() -> set[str]:
    return _loaded_by("import torch")


@pytest.mark.parametrize(
    "statement", ["import geco_server.main", "import geco.policy", "import geco"]
)
def test_importing_does_not_load_training(statement: str, torch_modules: set[str]) -> None:
    loaded = _loaded_by(statement)
    assert not [m for m in TRAINING_MODULES if m in loaded]
    assert not [m for m in loaded if m.startswith("geco.sim.")]
    # What torch loads itself (tqdm through torch.hub) is torch's; nothing else may add it.
    added = loaded - torch_modules
    assert not [m for m in added if any(m == t or m.startswith(t + ".") for t in TORCH_BROUGHT)]


def test_import_geco_is_lazy() -> None:
    loaded = _loaded_by("import geco")
    assert "torch" not in loaded and "geco.policy" not in loaded
    names = _loaded_by(
        "import geco\n"
        "assert sorted(geco.__all__) == sorted(set(geco.__all__))\n"
        "missing = [n for n in geco.__all__ if not hasattr(geco, n)]\n"
        "assert not missing, missing\n"
        "assert set(geco.__all__) <= set(dir(geco))\n"
        "assert geco.Trainer.__module__ == 'geco.training'\n"
        "assert geco.replace.__module__ == 'geco.config'"
    )
    assert "geco.training" in names


def test_unknown_attribute_of_geco() -> None:
    import geco

    assert not hasattr(geco, "no_such_name")
    with pytest.raises(AttributeError, match="no_such_name"):
        geco.__getattr__("no_such_name")
