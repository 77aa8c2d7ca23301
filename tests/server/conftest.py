"""gRPC fixtures: the REAL server (``python -m geco_server.main``) as a subprocess on free
loopback ports for HTTP and gRPC, serving ``tiny_checkpoint`` as model ``toy``.

``server`` is one server with default flags for the whole session; ``limits_server`` runs one
request at a time with a queue of one (deadline and overload tests); ``secure_server`` has
TLS and an API key; ``server_factory`` starts servers for one test. See ``grpc_support.py``.

For the in-process stacks of the one-request fast path: ``toy_service`` (an ``InferenceService``
over ``toy``, its worker running, long requests allowed) and ``record_worker_sends``.
"""

from __future__ import annotations

import shutil
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from grpc_support import (
    API_KEY,
    LONG_STEPS,
    ServerFactory,
    ServerProcess,
    make_certificate,
)

from geco_server.main import build_service
from geco_server.runtime.settings import ServerSettings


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


@pytest.fixture(scope="module")
def toy_service(toy_repository: Path) -> Iterator[Any]:
    settings = ServerSettings(model_repository=str(toy_repository), max_steps_limit=LONG_STEPS)
    service = build_service(settings)
    service.start()
    try:
        yield service
    finally:
        service.stop()


@pytest.fixture
def record_worker_sends(
    monkeypatch: pytest.MonkeyPatch,
) -> Callable[[type], list[tuple[str, bool]]]:
    """``record(protocol_class)``: from then on, (thread, sent) of every call of the class's
    ``send_from_thread``, which still does what it did."""

    def record(protocol: type) -> list[tuple[str, bool]]:
        calls: list[tuple[str, bool]] = []
        send_from_thread = protocol.send_from_thread

        def recorded(self: Any, *args: Any) -> bool:
            ok = send_from_thread(self, *args)
            calls.append((threading.current_thread().name, ok))
            return ok

        monkeypatch.setattr(protocol, "send_from_thread", recorded)
        return calls

    return record
