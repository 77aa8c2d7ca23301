"""The served protocols at the lowest uvicorn pyproject allows.

The fast paths subclass uvicorn's private protocol classes (``websocket/protocol.py``,
``http/protocol.py``, ``http/connections.py``), so pyproject pins uvicorn at both ends. Here the
floor release is pip-installed alone (no dependencies: the rest is this environment's) into a
throwaway folder put first on the path of a pytest run of the tests that drive those classes
over real sockets in process: the WebSocket worker send and lock-step reading, the HTTP worker
reply, the header deadline on both HTTP protocols, and the WebSocket keep-alive.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from packaging.version import Version
from server_harness import ROOT

#: The tests run at the floor: each drives the subclassed protocols over loopback.
FLOOR_TESTS = (
    "tests/server/test_ws_worker_send.py",
    "tests/server/test_http_worker_send.py",
    "tests/server/test_lean_paths.py",
    "tests/server/test_ws_keepalive.py",
)
INSTALL_TIMEOUT_S = 240
RUN_TIMEOUT_S = 240


def uvicorn_range() -> tuple[str, str]:
    """(floor, ceiling) of pyproject's ``"uvicorn>=floor,<ceiling"`` dependency."""
    specs = re.findall(r'^\s*"(uvicorn[^"]*)"', (ROOT / "pyproject.toml").read_text(), re.M)
    assert len(specs) == 1, f"pyproject's uvicorn dependencies: {specs}"
    match = re.fullmatch(r"uvicorn>=([0-9.]+),<([0-9.]+)", specs[0].replace(" ", ""))
    assert match, f"pyproject pins uvicorn as {specs[0]!r}: expected uvicorn>=FLOOR,<CEILING"
    return match.group(1), match.group(2)


def test_pyproject_bounds_uvicorn_on_both_sides() -> None:
    floor, ceiling = uvicorn_range()
    assert Version(floor) < Version(ceiling)


@pytest.mark.fresh_venv
@pytest.mark.slow  # pip, then a pytest run in a process of its own
@pytest.mark.timeout(INSTALL_TIMEOUT_S + RUN_TIMEOUT_S + 60)
def test_the_subclassed_protocols_work_at_the_floor(tmp_path: Path) -> None:
    floor, _ = uvicorn_range()
    target = tmp_path / "uvicorn-floor"
    install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target),
         f"uvicorn=={floor}"],
        capture_output=True, text=True, timeout=INSTALL_TIMEOUT_S,
    )  # fmt: skip
    if install.returncode:
        pytest.fail(f"pip install uvicorn=={floor} failed:\n{install.stdout}\n{install.stderr}")
    paths = [str(target), str(ROOT), str(ROOT / "server"), str(ROOT / "client")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
    env.pop("PYTEST_ADDOPTS", None)
    version = subprocess.run(
        [sys.executable, "-c", "import uvicorn; print(uvicorn.__version__, uvicorn.__file__)"],
        capture_output=True, text=True, timeout=60, env=env, cwd=ROOT,
    )  # fmt: skip
    assert version.returncode == 0, version.stderr
    found, where = version.stdout.split()
    assert Version(found) == Version(floor) and Path(where).is_relative_to(target), found
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *FLOOR_TESTS],
        capture_output=True, text=True, timeout=RUN_TIMEOUT_S, env=env, cwd=ROOT,
    )  # fmt: skip
    assert run.returncode == 0, f"at uvicorn {floor}:\n{run.stdout[-4000:]}\n{run.stderr[-2000:]}"
