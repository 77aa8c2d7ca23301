"""What the integration tests share: a server subprocess handle and factory, request builders.

See ``conftest.py`` for the fixtures built on these.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from geco.toy import PROMPT_KEY, STATE_KEY, label_state

ROOT = Path(__file__).resolve().parents[2]
MODEL = "toy"
NUM_LABELS = 3
HORIZON, ACTION_DIM = 4, 2
READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 15.0
#: Flags every test server gets unless the test passes its own value for the same flag:
#: text logs (readable in a failure report) and one torch thread (the CI box has two cores
#: shared by the server and the test's client threads).
BASE_FLAGS = {"--log-format": "text", "--threads": "1", "--log-level": "info"}
#: A server started with this ``--max-steps-limit`` accepts the "long" requests below.
LONG_STEPS_LIMIT = 4000
#: tolerance 0 never converges, so a request runs all its steps: ~0.15 ms each for the tiny
#: model at batch 1, so about 0.5 s of worker time (more on a loaded machine).
LONG_STEPS = 4000


def observation(label: int = 0, *, as_list: bool = False, **extra: Any) -> dict[str, Any]:
    """A toy observation (state of ``label``, its prompt), plus any request parameters."""
    state = label_state(label % NUM_LABELS, NUM_LABELS)
    obs: dict[str, Any] = {
        STATE_KEY: state.tolist() if as_list else state,
        PROMPT_KEY: f"go to target {label % NUM_LABELS}",
    }
    obs.update(extra)
    return obs


def json_observation(label: int = 0, **extra: Any) -> dict[str, Any]:
    return observation(label, as_list=True, **extra)


def long_request(**extra: Any) -> dict[str, Any]:
    """A JSON request that keeps the worker busy for ~0.5 s (needs ``LONG_STEPS_LIMIT``)."""
    return json_observation(0, max_steps=LONG_STEPS, tolerance=0.0, seed=1, **extra)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def server_env() -> dict[str, str]:
    # Drop GECO_* from the caller's environment: only the flags of the test configure a server.
    env = {k: v for k, v in os.environ.items() if not k.startswith("GECO_")}
    paths = [str(ROOT), str(ROOT / "server"), str(ROOT / "client")]
    if env.get("PYTHONPATH"):
        paths.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(paths)
    env["PYTHONUNBUFFERED"] = "1"
    return env


@dataclass
class ServerProcess:
    """One running server: its port, URLs, process and log file."""

    process: subprocess.Popen[bytes]
    port: int
    args: list[str]
    log_path: Path
    returncode: int | None = field(default=None)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        return self.process.pid

    def url(self, path: str) -> str:
        return self.base_url + path

    def client(self, **kwargs: Any) -> httpx.Client:
        kwargs.setdefault("timeout", 30.0)
        return httpx.Client(base_url=self.base_url, **kwargs)

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> ServerProcess:
        deadline = time.monotonic() + timeout_s
        last = "no answer yet"
        with httpx.Client(timeout=2.0) as client:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    raise ServerStartError(self, f"exited with {self.process.returncode}")
                try:
                    response = client.get(self.url("/readyz"))
                    if response.status_code == 200:
                        return self
                    last = f"/readyz {response.status_code}: {response.text[:200]}"
                except httpx.HTTPError as exc:
                    last = repr(exc)
                time.sleep(0.05)
        raise ServerStartError(self, f"not ready after {timeout_s:.0f} s ({last})")

    def metrics_text(self) -> str:
        with httpx.Client(timeout=10.0) as client:
            response = client.get(self.url("/metrics"))
        response.raise_for_status()
        return response.text

    def signal(self, signum: int = signal.SIGTERM) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signum)

    def wait(self, timeout_s: float) -> int:
        self.returncode = self.process.wait(timeout=timeout_s)
        return self.returncode

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """SIGTERM, wait up to ``timeout_s``, then SIGKILL; the exit code (negative if killed)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=10)
        self.returncode = self.process.returncode
        return self.returncode


class ServerStartError(RuntimeError):
    def __init__(self, server: ServerProcess, why: str) -> None:
        tail = server.log()[-4000:]
        super().__init__(f"server {' '.join(server.args)} {why}; log tail:\n{tail}")
        self.server = server
        self.address_in_use = "address already in use" in tail.lower()


def merge_flags(flags: Sequence[str]) -> list[str]:
    given = {f for f in flags if f.startswith("--")}
    merged = list(flags)
    for flag, value in BASE_FLAGS.items():
        if flag not in given:
            merged += [flag, value]
    return merged


class ServerFactory:
    """``factory(*flags, env=None, wait=True)`` starts a server; all are stopped at the end."""

    def __init__(self, repository: Path, workdir: Path) -> None:
        self.repository = repository
        self.workdir = workdir
        self.servers: list[ServerProcess] = []

    def __call__(
        self,
        *flags: str,
        env: dict[str, str] | None = None,
        repository: Path | None = None,
        wait: bool = True,
    ) -> ServerProcess:
        for attempt in range(3):  # a free port can be taken by someone else before we bind it
            server = self._spawn(list(flags), env, repository or self.repository)
            if not wait:
                return server
            try:
                return server.wait_ready()
            except ServerStartError as exc:
                server.stop(timeout_s=5)
                if not exc.address_in_use or attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def _spawn(
        self, flags: list[str], env: dict[str, str] | None, repository: Path
    ) -> ServerProcess:
        port = free_port()
        args = [
            sys.executable, "-m", "geco_server.main",
            "--model-repository", str(repository),
            "--host", "127.0.0.1",
            "--http-port", str(port),
            "--grpc-port", str(free_port()),
            *merge_flags(flags),
        ]  # fmt: skip
        log_path = self.workdir / f"server-{len(self.servers)}-{port}.log"
        with open(log_path, "wb") as log:
            process = subprocess.Popen(
                args,
                cwd=ROOT,
                env={**server_env(), **(env or {})},
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        server = ServerProcess(process, port, args, log_path)
        self.servers.append(server)
        return server

    def close(self) -> None:
        for server in self.servers:
            server.stop()


# --- small helpers the tests share --------------------------------------------------------


def assert_actions(actions: Any) -> np.ndarray:
    array = np.asarray(actions, dtype=np.float32)
    assert array.shape == (HORIZON, ACTION_DIM)
    assert np.isfinite(array).all()
    return array


def error_of(response: httpx.Response) -> dict[str, Any]:
    """The ``{"code", "message", "key"?}`` error of a JSON error response."""
    assert response.headers["content-type"].startswith("application/json"), response.headers
    body = response.json()
    assert set(body) == {"error"}, body
    assert "Traceback" not in response.text
    return body["error"]


@contextlib.contextmanager
def openpi_policy(server: ServerProcess, api_key: str | None = None) -> Iterator[Any]:
    """A stock openpi ``WebsocketClientPolicy`` on ``server``, closed afterwards."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    policy = WebsocketClientPolicy("127.0.0.1", server.port, api_key=api_key)
    try:
        yield policy
    finally:
        policy._ws.close()
