"""Reconnect after the server restarts mid-episode on the same ports, on every transport."""

from __future__ import annotations

import dataclasses
import socket
import subprocess

import numpy as np
from integration.support import ROOT, ServerFactory, ServerProcess, observation, server_env

import geco_client
from geco_client import ActionChunkBroker

from .support import urls


def restart(server: ServerProcess) -> ServerProcess:
    """Kill ``server`` and start the same command (same ports) again at once: nothing listens
    on its ports until the new process has imported, loaded and warmed up (seconds)."""
    server.process.kill()
    server.process.wait(timeout=10)
    log = open(server.log_path.with_suffix(".restart.log"), "wb")  # noqa: SIM115 - the child's
    process = subprocess.Popen(
        server.args, cwd=ROOT, env=server_env(), stdin=subprocess.DEVNULL, stdout=log,
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    return dataclasses.replace(server, process=process)


def refused(port: int) -> bool:
    """Whether a TCP connection to ``port`` on loopback is refused (nothing listens)."""
    try:
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    except ConnectionRefusedError:
        return True
    return False


def test_reconnects_after_a_restart_mid_episode(client_factory: ServerFactory) -> None:
    server = client_factory("--default-model", "toy")
    policies = {
        name: ActionChunkBroker(geco_client.connect(url, timeout=10, connect_timeout=60))
        for name, url in urls(server).items()
    }
    before = {  # one whole chunk executed: the next step replans
        name: [b.infer({**observation(0), "seed": 1}) for _ in range(b.replan_steps)]
        for name, b in policies.items()
    }
    replacement = restart(server)
    try:
        # The clients call while the server is down: they retry with backoff until it is up.
        assert refused(server.http_port) and refused(server.grpc_port), "no downtime to retry"
        for name, broker in policies.items():
            after = broker.infer({**observation(0), "seed": 1})  # a replanning step
            assert after["replanned"], name
            np.testing.assert_array_equal(after["actions"], before[name][0]["actions"])
    finally:
        for broker in policies.values():
            broker.close()
        replacement.stop()
