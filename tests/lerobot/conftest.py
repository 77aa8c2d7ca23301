"""LeRobot fixtures: the REAL server with its opt-in LeRobot port, over the bundled models.

``lerobot_server`` (one per module) serves ``models/`` with ``--lerobot-port`` and the alias
``user/act_so100`` for ``geco-metaworld-mt10``; its ``lerobot_target`` is ``127.0.0.1:<port>``.
``side_python`` is the LeRobot side environment's interpreter (``make lerobot-async-venv``);
the tests that run LeRobot's own client skip, saying so, where it is absent.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from served import ALIAS, ROOT, SIDE_VENV, LeRobotServer
from server_harness import ServerFactory, free_port


@pytest.fixture(scope="module")
def lerobot_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LeRobotServer]:
    factory = ServerFactory(ROOT / "models", tmp_path_factory.mktemp("lerobot-servers"))
    try:
        port = free_port()
        process = factory(
            "--lerobot-port", str(port), "--lerobot-models", f"{ALIAS}=geco-metaworld-mt10"
        )
        yield LeRobotServer(process, port)
    finally:
        factory.close()


@pytest.fixture(scope="session")
def side_python() -> Path:
    python = SIDE_VENV / "bin" / "python"
    if not (SIDE_VENV / ".async-installed").exists():
        pytest.skip(
            "LeRobot's side environment is absent: `make lerobot-async-venv` builds "
            f"{SIDE_VENV.name} (lerobot 0.4.4, its async client and Meta-World)"
        )
    return python
