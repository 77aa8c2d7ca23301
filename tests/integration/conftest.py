"""Integration fixtures: the REAL server (``python -m geco_server.main``) as a subprocess.

``server_factory`` (per test) and ``module_server_factory`` (per module), from
``tests/conftest.py``, start servers on free loopback ports with ``tiny_checkpoint`` as model
``toy``, wait for ``GET /readyz`` 200, and on teardown SIGTERM each one, wait, and kill it if it
does not exit. ``default_server`` is one module-scoped server with default flags. Every wait
here is bounded in time.

    def test_x(server_factory):
        srv = server_factory("--batching", "none", "--max-batch-size", "1")
        httpx.post(srv.url("/v1/models/toy/infer"), json=json_observation(0))

A test using one of these fixtures is marked ``slow`` (``PROCESS_FIXTURES`` in
``tests/conftest.py``).
"""

from __future__ import annotations

import pytest

from .support import ServerFactory, ServerProcess


@pytest.fixture(scope="module")
def default_server(module_server_factory: ServerFactory) -> ServerProcess:
    """One server with default flags (plus the base ones), shared by the module."""
    return module_server_factory()
