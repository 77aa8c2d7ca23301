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

Every engine command runs in a session of its own and, past its time limit, the whole session
is killed (``run_bounded``): podman runs helpers of its own (``storage-untar`` under
``import``, ``conmon``), and podman 4.3's ``import`` has been seen to spin at full CPU without
end, its helper with it. Killing only podman would leave the helper spinning and holding the
output pipe open, so the caller would never return and the machine would lose a core.
"""

from __future__ import annotations

import contextlib
import os
import resource
import shutil
import signal
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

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
        done = run_bounded(self.cmd(*args), timeout=timeout, input=input)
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


#: Seconds to wait for a killed session's pipes to close.
REAP_S = 10.0
#: podman's and buildah's helpers, re-executed from their own binary, that have been seen to
#: hang at start, spinning at full CPU without a syscall that blocks, never ending.
SPINNING_HELPERS = ("storage-untar", "buildah-copier")
#: A helper is spinning once it has used this much CPU with fewer voluntary context switches
#: than this (a working one waits on its pipe thousands of times; a spinning one had 5 to 20).
SPIN_CPU_S = 60.0
SPIN_MAX_SWITCHES = 200
#: Seconds between two looks at the session's helpers.
SPIN_POLL_S = 5.0


class HelperSpin(subprocess.TimeoutExpired):
    """The command's session was killed because one of its helpers spun (``SPINNING_HELPERS``);
    the command itself did nothing wrong and may be run again."""


def run_bounded(
    argv: Sequence[str],
    timeout: float,
    input: str | None = None,
    output: IO[str] | None = None,
    cwd: Path | None = None,
    env: Mapping[str, str] | None = None,
) -> subprocess.CompletedProcess[str]:
    """``argv`` in a session of its own, its output captured (or written to ``output``). Past
    ``timeout`` seconds, when one of its helpers spins (``HelperSpin``), or when the caller is
    interrupted, every process of the session is killed; a timeout then raises
    ``subprocess.TimeoutExpired`` as ``subprocess.run`` does."""
    captured = subprocess.PIPE if output is None else output
    process = subprocess.Popen(
        list(argv),
        stdin=subprocess.PIPE if input is not None else subprocess.DEVNULL,
        stdout=captured,
        stderr=captured if output is None else subprocess.STDOUT,
        text=True,
        cwd=cwd,
        env=None if env is None else dict(env),
        start_new_session=True,
    )
    deadline = time.monotonic() + timeout
    pending = input  # given once: a retried communicate() takes no input
    try:
        while True:
            left = deadline - time.monotonic()
            try:
                stdout, stderr = process.communicate(
                    pending, timeout=max(0.01, min(left, SPIN_POLL_S))
                )
                break
            except subprocess.TimeoutExpired:
                pending = None
                spinning = spinning_helper(process.pid)
                if spinning is None and time.monotonic() < deadline:
                    continue
                kill_session(process)
                stdout, stderr = _reap(process)
                if spinning is not None:
                    raise HelperSpin(list(argv), timeout, stdout, f"{stderr}\n{spinning}") from None
                raise subprocess.TimeoutExpired(list(argv), timeout, stdout, stderr) from None
    except BaseException:  # interrupted (a test's time limit, Ctrl-C): leave nothing running
        kill_session(process)
        _reap(process)
        raise
    return subprocess.CompletedProcess(list(argv), process.returncode, stdout or "", stderr or "")


def spinning_helper(session: int) -> str | None:
    """A description of a helper of ``session`` (``SPINNING_HELPERS``) that is spinning, if one
    is: ``SPIN_CPU_S`` of CPU used with fewer than ``SPIN_MAX_SWITCHES`` voluntary switches."""
    ticks = os.sysconf("SC_CLK_TCK")
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
            fields = text[text.rindex(")") + 2 :].split()  # fields[0] is stat's field 3
            if int(fields[3]) != session:
                continue
            comm = _helper_name(stat.parent, text[text.index("(") + 1 : text.rindex(")")])
            if comm not in SPINNING_HELPERS:
                continue
            cpu_s = (int(fields[11]) + int(fields[12])) / ticks
            if cpu_s < SPIN_CPU_S:
                continue
            switches = sum(
                int(line.split()[1])
                for task in (stat.parent / "task").iterdir()
                for line in (task / "status").read_text().splitlines()
                if line.startswith("voluntary_ctxt_switches")
            )
        except (OSError, ValueError, IndexError):
            continue  # it ended meanwhile
        if switches < SPIN_MAX_SWITCHES:
            return (
                f"{comm} (pid {stat.parent.name}) spun: {cpu_s:.0f} s of CPU, "
                f"{switches} voluntary context switches"
            )
    return None


def _helper_name(proc: Path, comm: str) -> str:
    """The name a process goes by: podman re-executes its own binary (``/proc/self/exe``, so the
    kernel's ``comm`` is ``exe``) with the helper's name as ``argv[0]``."""
    if comm in SPINNING_HELPERS:
        return comm
    argv0 = (proc / "cmdline").read_bytes().split(b"\0", 1)[0]
    return os.path.basename(argv0.decode(errors="replace"))


def kill_session(process: subprocess.Popen[str]) -> None:
    """SIGKILL to every process of ``process``'s session (it leads one: ``run_bounded``)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(process.pid, signal.SIGKILL)


def _reap(process: subprocess.Popen[str]) -> tuple[str, str]:
    try:
        stdout, stderr = process.communicate(timeout=REAP_S)
    except subprocess.TimeoutExpired:  # a process left the session and holds the pipe
        process.kill()
        return "", ""
    return stdout or "", stderr or ""


def _answers(argv: Sequence[str], timeout: float = 30.0) -> bool:
    try:
        done = run_bounded(argv, timeout=timeout)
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
