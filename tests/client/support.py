"""What the client tests share on top of ``tests/integration/support.py``: the URLs of a
server on every transport, and the server flags the shared test server runs with."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
from integration.support import ROOT, ServerProcess
from server_harness import LONG_STEPS

MT10_MODEL = "geco-metaworld-mt10"
API_KEY = "client-test-key-0123"
#: One request at a time and a queue of one (the overload test), long requests allowed (the
#: timeout tests), an API key (the authentication tests), the Meta-World model the default.
SHARED_FLAGS = (
    "--batching", "none", "--max-batch-size", "1", "--max-queue-size", "1",
    "--max-steps-limit", str(LONG_STEPS), "--default-model", MT10_MODEL,
)  # fmt: skip


def grpc_port(server: ServerProcess) -> int:
    return int(server.args[server.args.index("--grpc-port") + 1])  # whichever harness made it


def urls(server: ServerProcess, model: str | None = None) -> dict[str, str]:
    """The server's URL on each transport, for ``model`` (None: the server's default)."""
    host = "127.0.0.1"
    if model is None:
        return {
            "ws": f"ws://{host}:{server.port}",
            "http": f"http://{host}:{server.port}",
            "grpc": f"grpc://{host}:{grpc_port(server)}",
        }
    return {
        "ws": f"ws://{host}:{server.port}/ws/{model}",
        "http": f"http://{host}:{server.port}/{model}",
        "grpc": f"grpc://{host}:{grpc_port(server)}/{model}",
    }


def mt10_observation(seed: int = 0, prompt: str = "close the drawer") -> dict[str, Any]:
    state = np.random.default_rng(seed).normal(scale=0.1, size=39).astype(np.float32)
    return {"observation/state": state, "prompt": prompt}


def make_repository(root: Path, tiny_checkpoint: Path) -> Path:
    """``toy`` (the tiny test checkpoint) and the bundled Meta-World model."""
    repo = root / "client-repo"
    shutil.copytree(tiny_checkpoint, repo / "toy", ignore=shutil.ignore_patterns("train_state"))
    shutil.copytree(ROOT / "models" / MT10_MODEL, repo / MT10_MODEL)
    return repo


def run_script(
    args: list[str], timeout_s: float = 120.0, **kwargs: Any
) -> subprocess.CompletedProcess[str]:
    """A console script of this environment's client, bounded in time."""
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, timeout=timeout_s, **kwargs
    )
