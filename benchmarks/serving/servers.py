"""Server subprocesses on free loopback ports: ours (``geco_server.main``) and openpi's peer.

Each is started as its own process (``python -m ...``), so its start-to-ready time and resident
memory are its own; ``Started.ready_s`` is process start to the first 200 from its health URL.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import httpx
from common import ROOT
from trees import free_ports, tree_env

READY_TIMEOUT_S = 120.0
HERE = Path(__file__).resolve().parent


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


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GECO_")}
    paths = [str(ROOT), str(ROOT / "server"), str(ROOT / "client")]
    env["PYTHONPATH"] = os.pathsep.join([*paths, env.get("PYTHONPATH", "")])
    return env


def launch(
    cmd: Sequence[str], log_path: Path, env: dict[str, str] | None = None
) -> tuple[subprocess.Popen, float]:
    """Start ``cmd`` (output to ``log_path``; ``env``: this checkout's by default); the process
    and its start time."""
    started = time.perf_counter()
    log = log_path.open("wb")
    proc = subprocess.Popen(list(cmd), env=env or _env(), stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return proc, started


def wait_ready(proc: subprocess.Popen, started: float, health_url: str, log_path: Path) -> float:
    """Seconds from ``started`` until ``health_url`` answered 200 (the process must live)."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log_path.read_text(errors="replace")[-2000:]
            raise RuntimeError(f"server exited with {proc.returncode}:\n{tail}")
        try:
            if httpx.get(health_url, timeout=1.0).status_code == 200:
                return time.perf_counter() - started
        except httpx.HTTPError:
            pass
        time.sleep(0.02)
    stop(proc)
    raise RuntimeError(f"no answer from {health_url} within {READY_TIMEOUT_S:.0f} s")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


class Launcher:
    """Starts servers (possibly several at once), waits for them, and stops them all on exit."""

    def __init__(self, log_dir: Path, threads: int, device: str) -> None:
        self.log_dir, self.threads, self.device = log_dir, threads, device
        self._pending: list[tuple[subprocess.Popen, float, str, Path, int, int]] = []
        self._all: list[subprocess.Popen] = []

    def geco(
        self, name: str, repository: Path, batching: str = "iteration", tree: Path | None = None
    ) -> None:
        """A server of this checkout, or of another checkout's ``tree`` (``trees.tree_env``)."""
        http_port, grpc_port = free_ports(2)
        cmd = [
            sys.executable, "-m", "geco_server.main", "--model-repository", str(repository),
            "--host", "127.0.0.1", "--http-port", str(http_port), "--grpc-port", str(grpc_port),
            "--batching", batching, "--threads", str(self.threads), "--device", self.device,
            "--log-level", "warning", "--log-format", "text",
        ]  # fmt: skip
        env = None if tree is None else tree_env(tree)
        self._add(name, cmd, f"http://127.0.0.1:{http_port}/readyz", http_port, grpc_port, env)

    def openpi(self, name: str, checkpoint: Path) -> None:
        (port,) = free_ports(1)
        cmd = [
            sys.executable, str(HERE / "openpi_peer.py"), "--checkpoint", str(checkpoint),
            "--port", str(port), "--threads", str(self.threads), "--device", self.device,
        ]  # fmt: skip
        self._add(name, cmd, f"http://127.0.0.1:{port}/healthz", port, 0)

    def _add(
        self,
        name: str,
        cmd: list[str],
        url: str,
        http_port: int,
        grpc_port: int,
        env: dict[str, str] | None = None,
    ) -> None:
        log_path = self.log_dir / f"{name}.log"
        proc, started = launch(cmd, log_path, env)
        self._all.append(proc)
        self._pending.append((proc, started, url, log_path, http_port, grpc_port))

    def wait(self) -> list[Started]:
        """Every server launched since the last ``wait``, ready, in launch order."""
        out = []
        for proc, started, url, log_path, http_port, grpc_port in self._pending:
            ready_s = wait_ready(proc, started, url, log_path)
            out.append(Started(proc, http_port, grpc_port, ready_s, log_path))
        self._pending = []
        return out

    def close(self) -> None:
        for proc in self._all:
            stop(proc)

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
