"""Integration fixtures: the REAL server (``python -m geco_server.main``) as a subprocess.

``server_factory`` (per test) and ``module_server_factory`` (per module) start servers on a
free loopback port with a model repository made in tmp (``tiny_checkpoint`` copied to
``<repo>/toy`` without its ``train_state/``), wait for ``GET /readyz`` 200, and on teardown
SIGTERM each one, wait, and kill it if it does not exit. ``default_server`` is one
module-scoped server with default flags. Every wait here is bounded in time.

    def test_x(server_factory):
        srv = server_factory("--batching", "none", "--max-batch-size", "1")
        httpx.post(srv.url("/v1/models/toy/infer"), json=json_observation(0))

Every test here is marked ``slow`` (multi-process, as pyproject's marker describes).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from server_harness import make_repository

from .support import MODEL, ServerFactory, ServerProcess


@pytest.fixture(scope="session")
def model_repository(tmp_path_factory: pytest.TempPathFactory, tiny_checkpoint: Path) -> Path:
    """A model repository holding ``tiny_checkpoint`` as model ``toy`` (no train state)."""
    return make_repository(tmp_path_factory.mktemp("integration"), tiny_checkpoint, MODEL)


@pytest.fixture
def server_factory(model_repository: Path, tmp_path: Path) -> Iterator[ServerFactory]:
    """Start servers for one test: ``server_factory("--batching", "none", ...)``."""
    factory = ServerFactory(model_repository, tmp_path)
    try:
        yield factory
    finally:
        factory.close()


@pytest.fixture(scope="module")
def module_server_factory(
    model_repository: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerFactory]:
    """Like ``server_factory``, for servers a whole module shares."""
    factory = ServerFactory(model_repository, tmp_path_factory.mktemp("servers"))
    try:
        yield factory
    finally:
        factory.close()


@pytest.fixture(scope="module")
def default_server(module_server_factory: ServerFactory) -> ServerProcess:
    """One server with default flags (plus the base ones), shared by the module."""
    return module_server_factory()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # openpi_client's connect() predates websockets' context-manager-only style.
    here = Path(__file__).parent
    for item in items:
        if here in Path(item.fspath).parents:
            item.add_marker(pytest.mark.slow)
            item.add_marker(
                pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")
            )
