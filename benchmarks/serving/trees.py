"""What the benchmarks that run a server from another checkout share: free ports, its env."""

from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path


def free_ports(n: int) -> list[int]:
    """``n`` distinct free loopback ports (held open together while they are picked)."""
    with contextlib.ExitStack() as stack:
        ports = []
        for _ in range(n):
            s = stack.enter_context(socket.socket())
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
        return ports


def tree_env(tree: Path) -> dict[str, str]:
    """The environment that runs ``tree``'s code: its folders first on ``PYTHONPATH`` (ahead of
    the editable install's finder), no ``GECO_*`` settings of the caller's."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("GECO_")}
    env["PYTHONPATH"] = os.pathsep.join(str(tree / sub) for sub in ("", "server", "client"))
    env["PYTHONUNBUFFERED"] = "1"
    return env
