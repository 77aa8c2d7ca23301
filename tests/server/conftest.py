"""gRPC fixtures: the REAL server (``python -m geco_server.main``) as a subprocess on free
loopback ports for HTTP and gRPC, serving ``tiny_checkpoint`` as model ``toy``.

``server`` is one server with default flags for the whole session; ``limits_server`` runs one
request at a time with a queue of one (deadline and overload tests); ``secure_server`` has
TLS and an API key; ``server_factory`` starts servers for one test. See ``grpc_support.py``.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from grpc_support import (
    API_KEY,
    LONG_STEPS,
    ServerFactory,
    ServerProcess,
    make_certificate,
)


@pytest.fixture(scope="session")
def session_factory(
    toy_repository: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerFactory]:
    factory = ServerFactory(toy_repository, tmp_path_factory.mktemp("grpc-servers"))
    try:
        yield factory
    finally:
        factory.close()


@pytest.fixture(scope="session")
def server(session_factory: ServerFactory) -> ServerProcess:
    return session_factory()


@pytest.fixture(scope="session")
def limits_server(session_factory: ServerFactory) -> ServerProcess:
    """One request computed at a time, at most one queued; long requests allowed."""
    return session_factory(
        "--batching", "none", "--max-batch-size", "1", "--max-queue-size", "1",
        "--max-steps-limit", str(LONG_STEPS),
    )  # fmt: skip


@pytest.fixture(scope="session")
def tls_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command line is needed to make a test certificate")
    return make_certificate(tmp_path_factory.mktemp("tls"))


@pytest.fixture(scope="session")
def secure_server(session_factory: ServerFactory, tls_files: tuple[Path, Path]) -> ServerProcess:
    return session_factory(tls=tls_files, api_key=API_KEY)
