"""The codec state is the server's, built with its service: no module-level state keyed by a
service anywhere in the server, and two servers in one process share nothing."""

from __future__ import annotations

import ast
import asyncio
from pathlib import Path

import numpy as np
import pytest

from geco_client.images import encode_png
from geco_server.codec.served import ServedCodec
from geco_server.runtime.metadata import (
    ActionSpec,
    FeatureSpec,
    ModelMetadata,
    OodSetup,
    Replanning,
    SamplerDefaults,
)
from geco_server.runtime.settings import ServerSettings

pytestmark = pytest.mark.timeout(30)

SERVER = Path(__file__).resolve().parents[3] / "server" / "geco_server"
#: Calls that make a mutable cache when assigned at module level.
CACHES = {"WeakKeyDictionary", "WeakValueDictionary", "dict", "defaultdict", "OrderedDict", "set"}
#: A camera over ``OFFLOAD_BYTES``: it decodes in the pool.
BIG = FeatureSpec("big", "image", "uint8", (144, 160, 3))
CAMS = ModelMetadata(
    model="cams", name="cams", version="1", objective="geco", network="mlp",
    observation=(BIG,), prompts=("go",), action=ActionSpec("actions", 8, 2, 4),
    sampler=SamplerDefaults(10, 0.1, (0.1,)), ood=OodSetup("score", None),
    replanning=Replanning("cold", 4, ()),
)  # fmt: skip


def _module_state(path: Path) -> list[str]:
    """Module-level caches and ``global`` rebinding in one file, as ``line: what``."""
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in tree.body:
        value = node.value if isinstance(node, ast.Assign | ast.AnnAssign) else None
        if isinstance(value, ast.Call):
            func = value.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in CACHES:
                found.append(f"{node.lineno}: {name}()")
        empty = isinstance(value, ast.Dict) and not value.keys
        if empty or (isinstance(value, ast.List | ast.Set) and not value.elts):
            found.append(f"{node.lineno}: an empty {type(value).__name__.lower()}")
    for inner in ast.walk(tree):
        if isinstance(inner, ast.Global):
            found.append(f"{inner.lineno}: global {', '.join(inner.names)}")
        if isinstance(inner, ast.FunctionDef | ast.AsyncFunctionDef):
            for arg in inner.args.args:
                if arg.arg == "service" and ast.unparse(arg.annotation or ast.Name("")) == "Any":
                    found.append(f"{inner.lineno}: {inner.name}(service: Any)")
    return found


def test_the_scan_finds_every_form(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import weakref\n"
        "from typing import Any\n"
        "_A = weakref.WeakKeyDictionary()\n"
        "_B: dict[str, int] = dict()\n"
        "_C: list[int] = []\n"
        "def f(service: Any) -> None:\n"
        "    global _A\n"
    )
    assert len(_module_state(probe)) == 5


def test_no_module_level_state_in_the_server() -> None:
    files = sorted(SERVER.rglob("*.py"))
    assert len(files) > 40
    found = {str(p.relative_to(SERVER)): _module_state(p) for p in files}
    assert {p: f for p, f in found.items() if f} == {}


def test_each_server_has_its_own_codec_state() -> None:
    served = {"cams": CAMS}
    one = ServedCodec.build(served, ServerSettings())
    two = ServedCodec.build(served, ServerSettings(max_request_bytes=1 << 20))
    assert one.decoder is not two.decoder and one.decoder.pool is not two.decoder.pool
    assert one.limits.decode_budget_bytes != two.limits.decode_budget_bytes
    assert two.decoder.budget.total_bytes == 1 << 20
    assert set(one.images["cams"]) == {"big"}
    two.close()  # one server's pool ends; the other's still decodes off the loop
    frame = np.full(BIG.shape, 5, np.uint8)
    out = asyncio.run(one.decode_images("cams", {"big": encode_png(frame)}))
    assert np.array_equal(out["big"], frame)
    one.close()
