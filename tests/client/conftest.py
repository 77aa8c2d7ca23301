"""Client fixtures: the REAL server as a subprocess (``tests/integration``'s harness).

``shared_server`` serves the tiny ``toy`` checkpoint and the bundled Meta-World model (the
default) with an API key, one request at a time and a queue of one (see ``support.py``);
``client_factory`` starts servers for one test. A test using one of them is marked ``slow``
(``PROCESS_FIXTURES`` in ``tests/conftest.py``).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from integration.support import ServerFactory, ServerProcess

from .support import API_KEY, SHARED_FLAGS, make_repository


@pytest.fixture(scope="session")
def client_repository(tmp_path_factory: pytest.TempPathFactory, tiny_checkpoint: Path) -> Path:
    return make_repository(tmp_path_factory.mktemp("client"), tiny_checkpoint)


@pytest.fixture(scope="session")
def api_key_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("keys") / "keys.txt"
    path.write_text(f"# client test key\n{API_KEY}\n")
    return path


@pytest.fixture(scope="session")
def shared_server(
    client_repository: Path, api_key_file: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerProcess]:
    factory = ServerFactory(client_repository, tmp_path_factory.mktemp("client-servers"))
    try:
        yield factory(*SHARED_FLAGS, "--api-key-file", str(api_key_file))
    finally:
        factory.close()


@pytest.fixture
def client_factory(client_repository: Path, tmp_path: Path) -> Iterator[ServerFactory]:
    factory = ServerFactory(client_repository, tmp_path)
    try:
        yield factory
    finally:
        factory.close()
