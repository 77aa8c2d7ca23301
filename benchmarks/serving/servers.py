"""Server subprocesses on free loopback ports: ours (``geco_server.main``) and openpi's peer,
started, waited on and stopped by ``geco_server.launcher`` (the launcher the tests use too).

Each is started as its own process, so its start-to-ready time and resident memory are its
own; ``Started.ready_s`` is process start to the first 200 from its health URL.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from benchmarks.serving.common import ROOT
from geco_server.launcher import Child, free_ports, launch, server_command, source_env

READY_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 30.0


@dataclass
class Started:
    process: subprocess.Popen[bytes]
    http_port: int
    grpc_port: int
    ready_s: float
    log_path: Path

    @property
    def pid(self) -> int:
        return self.process.pid


class Launcher:
    """Starts servers (possibly several at once), waits for them, and stops them all on exit."""

    def __init__(self, log_dir: Path, threads: int, device: str) -> None:
        self.log_dir, self.threads, self.device = log_dir, threads, device
        self._pending: list[Child] = []
        self._all: list[Child] = []

    def geco(
        self,
        name: str,
        repository: Path,
        batching: str = "iteration",
        tree: Path | None = None,
        extra: Sequence[str] = (),
    ) -> None:
        """A server of this checkout, or of another checkout's ``tree`` (its code first on
        ``PYTHONPATH``); ``extra``: more ``geco-serve`` flags."""
        http_port, grpc_port = free_ports(2)
        flags = [
            "--batching", batching, "--threads", str(self.threads), "--device", self.device,
            "--log-level", "warning", "--log-format", "text", *extra,
        ]  # fmt: skip
        args = server_command(repository, http_port, grpc_port, flags)
        # Run from the tree: ``python -m`` puts the working folder first on sys.path.
        env = source_env(tree or ROOT)
        self._add(name, args, http_port, grpc_port, env, "/readyz", cwd=tree or ROOT)

    def openpi(self, name: str, checkpoint: Path) -> None:
        (port,) = free_ports(1)
        args = [
            sys.executable, "-m", "benchmarks.serving.openpi_peer", "--checkpoint", str(checkpoint),
            "--port", str(port), "--threads", str(self.threads), "--device", self.device,
        ]  # fmt: skip
        self._add(name, args, port, 0, source_env(ROOT), "/healthz")

    def _add(
        self,
        name: str,
        args: list[str],
        http_port: int,
        grpc_port: int,
        env: dict[str, str],
        health_path: str,
        cwd: Path | None = None,
    ) -> None:
        child = launch(
            args,
            self.log_dir / f"{name}.log",
            http_port=http_port,
            grpc_port=grpc_port,
            env=env,
            health_path=health_path,
            cwd=cwd,
        )
        self._all.append(child)
        self._pending.append(child)

    def wait(self) -> list[Started]:
        """Every server launched since the last ``wait``, ready, in launch order."""
        out = [
            Started(c.process, c.http_port, c.grpc_port, c.wait_ready(READY_TIMEOUT_S), c.log_path)
            for c in self._pending
        ]
        self._pending = []
        return out

    def close(self) -> None:
        for child in self._all:
            child.stop(STOP_TIMEOUT_S)

    def __enter__(self) -> Launcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def rss_mb(pid: int) -> float:
    """Resident memory of a process (``VmRSS`` of ``/proc/<pid>/status``), in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return round(int(line.split()[1]) / 1024, 1)
    raise RuntimeError(f"no VmRSS for pid {pid}")
