"""The container engine of this machine: Docker where its daemon answers, else podman.

Standard library only (``make image`` runs it with any Python 3.10+). Imported by
``build.py``, the container tests (tests/deploy) and the rolling-restart benchmark, so all of
them run containers the same way.

podman, as these machines need it:

- ``--runtime runc`` when runc is installed: podman's default crun refuses a host whose
  cgroup layout is a v1/v2 hybrid, as on these VMs; runc works on both.
- ``--ulimit nofile=…,nproc=…`` on ``run`` and ``build``: rootful podman asks for a million
  open files and processes by default, and runc cannot raise a limit above what podman itself
  holds without CAP_SYS_RESOURCE (``error setting rlimit type 7: operation not permitted``).
  The limits given are this process's own hard ones (processes also capped by ``pid_max``).
"""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field

ENGINES = ("docker", "podman")


@dataclass
class Engine:
    """One container engine: ``cmd("run", …)`` is the argv to run."""

    name: str
    argv: list[str]
    #: Flags every ``run``/``create``/``build`` needs on this machine (podman's ulimits).
    run_flags: list[str] = field(default_factory=list)

    def cmd(self, *args: str) -> list[str]:
        return [*self.argv, *args]

    def run(
        self, *args: str, timeout: float = 120.0, check: bool = True, input: str | None = None
    ) -> subprocess.CompletedProcess[str]:
        done = subprocess.run(
            self.cmd(*args),
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
            input=input,
            stdin=None if input is not None else subprocess.DEVNULL,
        )
        if check and done.returncode != 0:
            raise EngineError(
                f"{' '.join(self.cmd(*args))} exited {done.returncode}:\n"
                f"{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
            )
        return done

    def image_exists(self, image: str) -> bool:
        return self.run("image", "inspect", image, check=False, timeout=60).returncode == 0

    def image_size(self, image: str) -> int:
        """The image's size in bytes (uncompressed, as ``images`` shows it)."""
        out = self.run("image", "inspect", "--format", "{{.Size}}", image, timeout=60).stdout
        return int(out.strip().splitlines()[0])

    def image_config(self, image: str, go_template: str) -> str:
        return self.run("image", "inspect", "--format", go_template, image, timeout=60).stdout

    @property
    def is_podman(self) -> bool:
        return self.name == "podman"


class EngineError(RuntimeError):
    pass


def _answers(argv: Sequence[str], timeout: float = 30.0) -> bool:
    try:
        done = subprocess.run(
            list(argv), capture_output=True, timeout=timeout, check=False, stdin=subprocess.DEVNULL
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def podman_ulimits() -> list[str]:
    nofile = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
    nproc = resource.getrlimit(resource.RLIMIT_NPROC)[1]
    try:
        with open("/proc/sys/kernel/pid_max") as f:
            pid_max = int(f.read())
    except (OSError, ValueError):
        pid_max = 32768
    caps = []
    for limit, cap in ((nofile, 1 << 20), (nproc, pid_max)):
        caps.append(cap if limit == resource.RLIM_INFINITY else min(limit, cap))
    return ["--ulimit", f"nofile={caps[0]}:{caps[0]}", "--ulimit", f"nproc={caps[1]}:{caps[1]}"]


def find_engine(prefer: str | None = None) -> Engine | None:
    """The first engine that works here (``docker info`` / ``podman info`` answer, not merely a
    binary on PATH: some machines have a docker CLI and no daemon). ``prefer``: only that one.
    ``GECO_CONTAINER_ENGINE`` (docker or podman) picks one too."""
    prefer = prefer or os.environ.get("GECO_CONTAINER_ENGINE") or None
    for name in (prefer,) if prefer else ENGINES:
        if name not in ENGINES:
            raise ValueError(f"unknown container engine {name!r}; use one of {ENGINES}")
        if shutil.which(name) is None or not _answers([name, "info"]):
            continue
        if name == "docker":
            return Engine("docker", ["docker"])
        argv = ["podman"]
        if shutil.which("runc"):
            argv += ["--runtime", "runc"]
        return Engine("podman", argv, podman_ulimits())
    return None
