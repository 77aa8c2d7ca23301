"""The container engine's command runner (``deploy/image/engine.py``'s ``run_bounded``): past its
limit it kills the command's whole session, helpers included, and returns.

The case it exists for: podman's ``import`` hangs spinning, and its ``storage-untar`` helper
spins with it, holding the output pipe. Here a shell stands in for podman (a child that keeps
the pipe open and never ends); no engine is needed.
"""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from waiting import wait_for

from .containers import run_bounded

engine = importlib.import_module("engine")  # deploy/image's, on sys.path through containers

pytestmark = pytest.mark.timeout(60)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


def test_a_hung_command_and_its_helper_are_killed_at_the_limit(tmp_path: Path) -> None:
    pidfile = tmp_path / "helper.pid"
    script = f"sleep 300 & echo $! > {pidfile}; echo started; wait"
    started = time.monotonic()
    with pytest.raises(subprocess.TimeoutExpired) as raised:
        run_bounded(["sh", "-c", script], timeout=2.0)
    assert time.monotonic() - started < 20, "the runner waited on the helper's open pipe"
    assert "started" in (raised.value.output or "")
    helper = int(pidfile.read_text())
    wait_for(lambda: not _alive(helper), 10, f"helper {helper} killed with its session")


def test_a_command_that_ends_gives_its_output_and_code() -> None:
    done = run_bounded(["sh", "-c", "echo out; echo err >&2; exit 3"], timeout=30.0)
    assert (done.returncode, done.stdout, done.stderr) == (3, "out\n", "err\n")


def test_output_to_a_file_takes_both_streams(tmp_path: Path) -> None:
    log = tmp_path / "log"
    with open(log, "w") as out:
        done = run_bounded(["sh", "-c", "echo one; echo two >&2"], timeout=30.0, output=out)
    assert done.returncode == 0
    assert sorted(log.read_text().split()) == ["one", "two"]


def test_a_spinning_helper_is_killed_early_and_said_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A helper named as podman's (a copy of sh called ``buildah-copier``) that spins without a
    blocking syscall is caught once it has used ``SPIN_CPU_S`` of CPU, long before the limit."""
    monkeypatch.setattr(engine, "SPIN_CPU_S", 1.0)
    monkeypatch.setattr(engine, "SPIN_POLL_S", 0.2)
    helper = tmp_path / "buildah-copier"
    shutil.copy("/bin/sh", helper)
    started = time.monotonic()
    with pytest.raises(engine.HelperSpin) as raised:
        engine.run_bounded(["sh", "-c", f"{helper} -c 'while :; do :; done' & wait"], timeout=50.0)
    assert time.monotonic() - started < 30
    assert "buildah-copier" in str(raised.value.stderr)


def test_a_helper_re_executed_under_its_own_name_is_caught(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """podman starts its helpers as ``/proc/self/exe`` with the helper's name as ``argv[0]``:
    the kernel calls the process ``exe`` (here: ``sh``), the helper's name is only in its
    command line, and it is caught by that name."""
    monkeypatch.setattr(engine, "SPIN_CPU_S", 1.0)
    monkeypatch.setattr(engine, "SPIN_POLL_S", 0.2)
    bash = shutil.which("bash") or "/bin/bash"
    script = "exec -a buildah-copier sh -c 'while :; do :; done'"
    with pytest.raises(engine.HelperSpin) as raised:
        engine.run_bounded([bash, "-c", f'{bash} -c "{script}" & wait'], timeout=50.0)
    assert "buildah-copier" in str(raised.value.stderr)


def test_a_busy_helper_that_blocks_on_its_pipe_is_left_alone(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A helper of the same name that uses CPU while waiting on a full pipe time and again (as
    a working one does) is not taken for a spin."""
    monkeypatch.setattr(engine, "SPIN_CPU_S", 0.3)
    monkeypatch.setattr(engine, "SPIN_POLL_S", 0.2)
    helper = tmp_path / "storage-untar"
    shutil.copy(shutil.which("yes") or "/usr/bin/yes", helper)
    script = f"{helper} | (sleep 1; head -c 300000000 > /dev/null); echo ok"
    done = engine.run_bounded(["sh", "-c", script], timeout=50.0)
    assert done.stdout == "ok\n"
