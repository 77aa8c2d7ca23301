"""LeRobot fixtures: the REAL server with its opt-in LeRobot port, over the bundled models.

``lerobot_server`` (one per module) serves ``models/`` with ``--lerobot-port`` and the alias
``user/act_so100`` for ``geco-metaworld-mt10``; its ``lerobot_target`` is ``127.0.0.1:<port>``.
``side`` is a LeRobot release line's side environment (``benchmarks/serving/lerobot_side.py``),
parametrized over 0.4.x and 0.3.x by the tests that ask for ``side`` and pinned to 0.4.x by
those that ask for ``side_04``; each skips, saying which ``make`` target builds it, where
that environment is absent.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from served import ALIAS, ROOT, LeRobotServer
from server_harness import ServerFactory, free_port

from benchmarks.serving.lerobot_side import SIDES, Side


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


def _present(line: str) -> Side:
    side = SIDES[line]
    if not side.present:
        pytest.skip(side.absent_reason())
    return side


@pytest.fixture(params=sorted(SIDES, reverse=True), ids=lambda line: f"lerobot{line}")
def side(request: pytest.FixtureRequest) -> Side:
    return _present(request.param)


@pytest.fixture
def side_04() -> Side:
    return _present("0.4")
