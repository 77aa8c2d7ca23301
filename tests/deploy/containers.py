"""The image, built for real, and containers of it on loopback.

The engine is ``deploy/image/engine.py``'s (Docker where its daemon answers, else podman with
runc and this machine's ulimits) and the image is what ``make image`` builds
(``deploy/image/build.py``, run as a subprocess: the same command, the same layer cache).
Every published port is bound to 127.0.0.1; every wait polls something observable through
``waiting.wait_for``.
"""

from __future__ import annotations

import itertools
import os
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
from server_harness import free_ports, metric_value
from waiting import Unmet, wait_for

from .shipped import ROOT

sys.path.insert(0, str(ROOT / "deploy" / "image"))
from engine import Engine, find_engine, run_bounded

BUILD_SCRIPT = ROOT / "deploy" / "image" / "build.py"
IMAGE = "geco-serve:latest"
#: A cold build here: debootstrap (about a minute, once per machine) + torch from local disk +
#: the project's dependencies from the index: 2 to 4 minutes on 2 busy cores; cached, seconds.
BUILD_TIMEOUT_S = 1200.0
READY_TIMEOUT_S = 90.0
#: `stop -t` as the README says: the drain (GECO_SHUTDOWN_GRACE_S, 30 s) plus a margin.
STOP_GRACE_S = 40
_names = itertools.count()


@dataclass
class BuiltImage:
    engine: Engine
    tag: str
    build_s: float
    size_bytes: int
    log: str


def engine() -> Engine | None:
    return find_engine()


def build_image(engine: Engine, log_path: Path) -> BuiltImage:
    """``make image``'s own command; its output goes to ``log_path``."""
    started = time.monotonic()
    with open(log_path, "w") as log:
        # In a session of its own, killed whole at the limit or when the test is interrupted.
        done = run_bounded(
            [sys.executable, str(BUILD_SCRIPT), "--engine", engine.name],
            timeout=BUILD_TIMEOUT_S,
            output=log,
            cwd=ROOT,
        )
    text = log_path.read_text(errors="replace")
    if done.returncode != 0:
        raise AssertionError(f"make image failed ({done.returncode}):\n{text[-6000:]}")
    return BuiltImage(engine, IMAGE, time.monotonic() - started, engine.image_size(IMAGE), text)


@dataclass
class Container:
    """One detached container of the image, its ports published on 127.0.0.1."""

    engine: Engine
    name: str
    http_port: int
    grpc_port: int
    argv: list[str]
    channels: list[Any] = field(default_factory=list)

    @classmethod
    def start(
        cls,
        engine: Engine,
        image: str,
        *server_flags: str,
        env: dict[str, str] | None = None,
        read_only: bool = True,
        extra: Sequence[str] = (),
    ) -> Container:
        """``run -d`` as the Kubernetes manifest runs it: a read-only root filesystem with a
        tmpfs on /tmp (the manifest's emptyDir), the image's user; ``--init`` as compose."""
        name = f"geco-test-{os.getpid()}-{next(_names)}"
        http_port, grpc_port = free_ports(2)
        argv = engine.cmd("run", "-d", "--name", name, *engine.run_flags)
        if read_only:
            argv += ["--read-only", "--tmpfs", "/tmp:rw,size=64m,mode=1777"]
        argv += ["-p", f"127.0.0.1:{http_port}:8000", "-p", f"127.0.0.1:{grpc_port}:8001"]
        for key, value in (env or {}).items():
            argv += ["-e", f"{key}={value}"]
        argv += [*extra, image, *server_flags]
        done = run_bounded(argv, timeout=120)
        container = cls(engine, name, http_port, grpc_port, argv)
        if done.returncode != 0:
            container.remove()
            raise AssertionError(f"{' '.join(argv)} exited {done.returncode}: {done.stderr}")
        return container

    # --- what it is doing ---------------------------------------------------------------

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.http_port}"

    def inspect(self, template: str) -> str:
        return self.engine.run(
            "inspect", "--format", template, self.name, timeout=60
        ).stdout.strip()

    def status(self) -> str:
        return self.inspect("{{.State.Status}}")

    def exit_code(self) -> int:
        return int(self.inspect("{{.State.ExitCode}}"))

    def logs(self) -> str:
        done = self.engine.run("logs", self.name, check=False, timeout=60)
        return done.stdout + done.stderr

    def process_uid(self) -> int:
        """The real uid of the container's main process, as this host's kernel sees it."""
        pid = int(self.inspect("{{.State.Pid}}"))
        status = Path(f"/proc/{pid}/status").read_text()
        match = re.search(r"^Uid:\s+(\d+)", status, re.M)
        assert match, status
        return int(match.group(1))

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> Container:
        with httpx.Client(timeout=2.0, trust_env=False) as client:

            def ready() -> bool | Unmet:
                state = self.status()
                if state not in ("running", "created", "configured"):
                    raise AssertionError(f"{self.name} is {state}:\n{self.logs()[-4000:]}")
                response = client.get(f"{self.base_url}/readyz")
                return response.status_code == 200 or Unmet(f"/readyz {response.status_code}")

            wait_for(ready, timeout_s, f"{self.name} /readyz 200", interval_s=0.1,
                     ignore=(httpx.HTTPError,))  # fmt: skip
        return self

    def healthcheck(self) -> int:
        """The image's HEALTHCHECK, run now by the engine (podman); Docker runs it on its own
        schedule, so there the last result is waited for."""
        if self.engine.is_podman:
            return self.engine.run(
                "healthcheck", "run", self.name, check=False, timeout=60
            ).returncode

        def healthy() -> str | Unmet:
            state = self.inspect("{{.State.Health.Status}}")
            return state if state in ("healthy", "unhealthy") else Unmet(state)

        return 0 if wait_for(healthy, 60, "docker's health check") == "healthy" else 1

    def metrics_text(self) -> str:
        response = httpx.get(f"{self.base_url}/metrics", timeout=10.0, trust_env=False)
        response.raise_for_status()
        return response.text

    def metric(self, name: str, *, default: float | None = None, **labels: str) -> float:
        return metric_value(self.metrics_text(), name, default=default, **labels)

    # --- ending it ------------------------------------------------------------------------

    def stop(self, grace_s: int = STOP_GRACE_S) -> tuple[int, float]:
        """``stop -t grace_s`` (SIGTERM, then SIGKILL after grace_s): its exit code and the
        seconds the stop took."""
        started = time.monotonic()
        self.engine.run("stop", "-t", str(grace_s), self.name, timeout=grace_s + 60)
        took = time.monotonic() - started
        wait_for(lambda: self.status() == "exited", 30, f"{self.name} to exit")
        return self.exit_code(), took

    def remove(self) -> None:
        for channel in self.channels:
            channel.close()
        self.channels.clear()
        now = ("-t", "0") if self.engine.is_podman else ()  # no stop grace: it is over
        self.engine.run("rm", "-f", *now, self.name, check=False, timeout=120)
