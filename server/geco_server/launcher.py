"""The server (or any peer) as a child process on free loopback ports: the one launcher the
test suite and the benchmarks share.

    http_port, grpc_port = free_ports(2)
    args = server_command(repository, http_port, grpc_port, ["--threads", "1"])
    child = launch(args, log_path, http_port=http_port, grpc_port=grpc_port, env=source_env(root))
    child.wait_ready()             # GET /readyz answered 200, or LaunchError with the log tail
    ...
    child.stop()                   # SIGTERM, then SIGKILL after the grace

Every wait is bounded and polls something observable (the process, its health URL). Only
the standard library is imported: a benchmark's client process stays light.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import ssl
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

LOOPBACK = "127.0.0.1"
READY_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 15.0
POLL_S = 0.02


def free_ports(count: int) -> list[int]:
    """``count`` distinct free loopback ports (each held open until all are chosen)."""
    with contextlib.ExitStack() as stack:
        ports = []
        for _ in range(count):
            sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
            sock.bind((LOOPBACK, 0))
            ports.append(sock.getsockname()[1])
        return ports


def free_port() -> int:
    return free_ports(1)[0]


def source_env(tree: Path, extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The caller's environment for a child that runs ``tree``'s code: no ``GECO_*`` setting of
    the caller's (only the child's flags configure a server), ``tree``, ``tree/server`` and
    ``tree/client`` first on ``PYTHONPATH`` (ahead of any installed copy), unbuffered output,
    then ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("GECO_")}
    paths = [str(tree), str(tree / "server"), str(tree / "client")]
    if env.get("PYTHONPATH"):
        paths.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(paths)
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra or {})
    return env


def server_command(
    repository: Path | str, http_port: int, grpc_port: int, flags: Sequence[str] = ()
) -> list[str]:
    """``python -m geco_server.main`` serving ``repository`` on loopback at these ports."""
    return [
        sys.executable, "-m", "geco_server.main",
        "--model-repository", str(repository),
        "--host", LOOPBACK,
        "--http-port", str(http_port),
        "--grpc-port", str(grpc_port),
        *flags,
    ]  # fmt: skip


class LaunchError(RuntimeError):
    """A child that exited, or did not become ready in time; the message ends with its log."""

    def __init__(self, child: Child, why: str) -> None:
        self.child, self.why = child, why
        self.log_tail = child.log()[-4000:]
        super().__init__(f"{' '.join(child.args)} {why}; log tail:\n{self.log_tail}")

    @property
    def address_in_use(self) -> bool:
        """The child lost its port to another process between choosing and binding it."""
        return "address already in use" in self.log_tail.lower()


@dataclass
class Child:
    """A launched process: its arguments, ports, log file, start time (``perf_counter``), and
    the certificate that its HTTPS port presents (``cafile``; None: plain HTTP)."""

    process: subprocess.Popen[bytes]
    args: list[str]
    log_path: Path
    http_port: int
    grpc_port: int = 0
    started: float = 0.0
    health_path: str = "/readyz"
    cafile: Path | None = None

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def health_url(self) -> str:
        scheme = "https" if self.cafile else "http"
        return f"{scheme}://{LOOPBACK}:{self.http_port}{self.health_path}"

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> float:
        """Seconds from the start until the health URL answered 200. Raises
        :class:`LaunchError` at once if the process exits, or after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        context = ssl.create_default_context(cafile=str(self.cafile)) if self.cafile else None
        # No proxy from the environment: the child listens on loopback.
        opener = urllib.request.build_opener(
            urllib.request.ProxyHandler({}), urllib.request.HTTPSHandler(context=context)
        )
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise LaunchError(self, f"exited with {self.process.returncode}")
            try:
                with opener.open(self.health_url, timeout=1.0) as reply:
                    if reply.status == 200:
                        return time.perf_counter() - self.started
            except (OSError, urllib.error.URLError):
                pass  # not listening yet, or not ready (urllib raises on a 503)
            time.sleep(POLL_S)
        raise LaunchError(self, f"not ready: no 200 from {self.health_url} in {timeout_s:.0f} s")

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """SIGTERM, wait up to ``timeout_s``, then SIGKILL; the exit code (negative if by a
        signal)."""
        return stop(self.process, timeout_s)


def launch(
    args: Sequence[str],
    log_path: Path,
    *,
    http_port: int,
    grpc_port: int = 0,
    env: Mapping[str, str] | None = None,
    cwd: Path | None = None,
    health_path: str = "/readyz",
) -> Child:
    """Start ``args`` with stdout and stderr to ``log_path`` and no stdin; not waited on."""
    started = time.perf_counter()
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            list(args),
            cwd=cwd,
            env=dict(env) if env is not None else None,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    return Child(process, list(args), log_path, http_port, grpc_port, started, health_path)


def stop(process: subprocess.Popen[bytes], timeout_s: float = STOP_TIMEOUT_S) -> int | None:
    """SIGTERM ``process`` (if it still runs), wait up to ``timeout_s``, then SIGKILL."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)
    return process.returncode
