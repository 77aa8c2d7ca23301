"""A real server and other processes on loopback: start, wait until they answer, stop.

The server is ``server_harness``'s (``python -m geco_server.main`` on free ports); every wait
polls an observable state through ``waiting.wait_for``, bounded in time.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import httpx
from server_harness import ServerFactory, ServerProcess, free_port
from waiting import Unmet, wait_for

from geco_server.launcher import stop

from .shipped import GRPC_PORT, HTTP_PORT

READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 45.0


def dead_target() -> str:
    """A loopback address nothing listens on (a port just freed; nobody binds it again soon)."""
    return f"127.0.0.1:{free_port()}"


def wait_http_ok(
    url: str, timeout_s: float, process: subprocess.Popen[bytes] | None = None
) -> None:
    """Poll ``url`` until it answers 200; fail early if ``process`` exits. A ``TimeoutError``
    after ``timeout_s``, naming the last answer."""
    with httpx.Client(timeout=2.0, trust_env=False) as client:

        def ok() -> bool | Unmet:
            if process is not None and process.poll() is not None:
                raise RuntimeError(f"exited with {process.returncode} before {url} answered 200")
            response = client.get(url)
            return response.status_code == 200 or Unmet(
                f"{response.status_code}: {response.text[:200]}"
            )

        try:
            wait_for(
                ok, timeout_s, f"{url} to answer 200", interval_s=0.1, ignore=(httpx.HTTPError,)
            )
        except AssertionError as exc:
            raise TimeoutError(str(exc)) from None


def stop_process(process: subprocess.Popen[bytes], timeout_s: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM, wait, then SIGKILL (``geco_server.launcher.stop``): the exit code (negative
    when killed)."""
    code = stop(process, timeout_s)
    assert code is not None  # stop waits for the process to end
    return code


# --- the server ----------------------------------------------------------------------------


class Server(ServerProcess):
    """A running server (``server_harness``), mapping the ports the shipped files name onto its
    own free ones."""

    def port_for(self, shipped_port: int) -> int:
        """The test server's port standing in for a port the shipped files name."""
        return {HTTP_PORT: self.http_port, GRPC_PORT: self.grpc_port}[shipped_port]


def start_server(
    repository: Path, workdir: Path, *flags: str, env: dict[str, str] | None = None
) -> Server:
    """``python -m geco_server.main`` on free loopback ports (``env``: variables added to its
    environment), waited on until /readyz is 200; stop it with ``server.stop()``."""
    factory = ServerFactory(
        repository,
        workdir,
        base_flags={"--threads": "1", "--log-format": "text"},
        ready_timeout_s=READY_TIMEOUT_S,
        process_type=Server,
    )
    server = factory(*flags, env=env)
    assert isinstance(server, Server)
    return server


def grpc_health(port: int, service: str = "", timeout_s: float = 5.0) -> str:
    """``grpc.health.v1.Health/Check`` on loopback: the status name (``SERVING``, …)."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout_s)
    return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
