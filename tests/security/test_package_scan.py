"""No unsafe deserialisation or dynamic code anywhere in the shipped packages.

Scans every Python file of ``geco/``, ``server/`` and ``client/`` (the generated protobuf code
included: it is plain descriptors) with the ``ast`` module, so strings and comments that merely
mention these names do not count, and flags: any import of ``pickle``/``cPickle``/``dill``/
``shelve``/``marshal``/``joblib``; calls of ``eval``, ``exec``, ``compile``, ``__import__``;
``torch.load`` without ``weights_only=True``; ``numpy.load`` with ``allow_pickle=True``;
``yaml.load`` (use ``safe_load``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("geco", "server", "client")
UNSAFE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "shelve", "marshal", "joblib"}
UNSAFE_BUILTINS = {"eval", "exec", "compile", "__import__"}


def _python_files() -> list[Path]:
    files = []
    for package in PACKAGES:
        files += [p for p in (ROOT / package).rglob("*.py") if "egg-info" not in str(p)]
    return sorted(files)


def _keyword(call: ast.Call, name: str) -> ast.expr | None:
    return next((k.value for k in call.keywords if k.arg == name), None)


def _is_true(node: ast.expr | None) -> bool:
    return isinstance(node, ast.Constant) and node.value is True


def _dotted(node: ast.expr) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def findings(source: str, where: str) -> list[str]:
    """Every unsafe construct in ``source``, as ``where:line: what``."""
    found = []
    for node in ast.walk(ast.parse(source)):
        line = getattr(node, "lineno", 0)
        if isinstance(node, ast.Import):
            names = [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [(node.module or "").split(".")[0]]
        else:
            names = []
        found += [f"{where}:{line}: imports {n}" for n in names if n in UNSAFE_MODULES]
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func)
        if name in UNSAFE_BUILTINS or name in {f"builtins.{b}" for b in UNSAFE_BUILTINS}:
            found.append(f"{where}:{line}: calls {name}()")
        elif name == "torch.load" or name.endswith(".torch.load"):
            if not _is_true(_keyword(node, "weights_only")):
                found.append(f"{where}:{line}: torch.load without weights_only=True")
        elif name in {"np.load", "numpy.load"} and _is_true(_keyword(node, "allow_pickle")):
            found.append(f"{where}:{line}: numpy.load(allow_pickle=True)")
        elif name == "yaml.load":
            found.append(f"{where}:{line}: yaml.load (use yaml.safe_load)")
    return found


def test_the_scan_sees_every_package() -> None:
    files = _python_files()
    assert {f.relative_to(ROOT).parts[0] for f in files} == set(PACKAGES)
    assert len(files) > 30


#: The one reviewed exception: LeRobot's stock client speaks pickle, so the LeRobot port
#: reads it through an allow-list unpickler (``find_class`` admits named inert classes only,
#: the opcodes are scanned before anything runs; tests/lerobot fuzzes it). That module may
#: import ``pickle`` to subclass ``pickle.Unpickler``, and nothing else: no ``pickle.load`` or
#: ``pickle.loads`` call, no other unpickler (``test_the_allow_list_module_only_subclasses``).
ALLOW_LIST_UNPICKLER = "server/geco_server/lerobot/unpickler.py"


def test_no_unsafe_deserialisation_or_dynamic_code() -> None:
    problems = []
    for path in _python_files():
        where = str(path.relative_to(ROOT))
        found = findings(path.read_text(encoding="utf-8"), where)
        if where == ALLOW_LIST_UNPICKLER:
            found = [f for f in found if not f.endswith(": imports pickle")]
        problems += found
    assert problems == []


def test_the_allow_list_module_only_subclasses_the_unpickler() -> None:
    tree = ast.parse((ROOT / ALLOW_LIST_UNPICKLER).read_text(encoding="utf-8"))
    uses = [
        _dotted(node) for node in ast.walk(tree) if isinstance(node, ast.Attribute)
        and isinstance(node.value, ast.Name) and node.value.id == "pickle"
    ]  # fmt: skip
    assert uses == ["pickle.Unpickler"], uses
    subclasses = [
        node.name for node in ast.walk(tree) if isinstance(node, ast.ClassDef)
        and any(_dotted(b) == "pickle.Unpickler" for b in node.bases)
    ]  # fmt: skip
    assert len(subclasses) == 1
    methods = {
        n.name for node in ast.walk(tree) if isinstance(node, ast.ClassDef)
        and node.name == subclasses[0] for n in node.body if isinstance(n, ast.FunctionDef)
    }  # fmt: skip
    assert {"find_class", "persistent_load"} <= methods, methods


@pytest.mark.parametrize(
    ("source", "what"),
    [
        ("import pickle", "imports pickle"),
        ("from dill import loads", "imports dill"),
        ("import torch\ntorch.load('x')", "torch.load without"),
        ("import torch\ntorch.load('x', weights_only=False)", "torch.load without"),
        ("eval('1')", "calls eval"),
        ("exec('x = 1')", "calls exec"),
        ("import numpy as np\nnp.load('x', allow_pickle=True)", "allow_pickle"),
        ("import yaml\nyaml.load(s)", "yaml.load"),
    ],
)
def test_the_scan_catches_each_pattern(source: str, what: str) -> None:
    assert any(what in f for f in findings(source, "x.py")), findings(source, "x.py")


@pytest.mark.parametrize(
    "source",
    [
        "import torch\ntorch.load('x', weights_only=True)",
        "s = 'never eval( or pickle'  # a mention is not a use",
        "model.eval()",  # nn.Module.eval: a method, not the builtin
        "import yaml\nyaml.safe_load(s)",
    ],
)
def test_the_scan_passes_safe_code(source: str) -> None:
    assert findings(source, "x.py") == []
