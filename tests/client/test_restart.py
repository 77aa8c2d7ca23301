"""Reconnect after the server restarts mid-episode on the same ports, on every transport."""

from __future__ import annotations

import dataclasses
import subprocess
import threading
import time

import numpy as np
from integration.support import ROOT, ServerFactory, ServerProcess, observation, server_env

import geco_client
from geco_client import ActionChunkBroker

from .support import urls


def restart(server: ServerProcess, delay_s: float) -> ServerProcess:
    """Kill ``server``, wait ``delay_s``, start the same command (same ports) again."""
    server.process.kill()
    server.process.wait(timeout=10)
    time.sleep(delay_s)
    log = open(server.log_path.with_suffix(".restart.log"), "wb")  # noqa: SIM115 - the child's
    process = subprocess.Popen(
        server.args, cwd=ROOT, env=server_env(), stdin=subprocess.DEVNULL, stdout=log,
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    return dataclasses.replace(server, process=process)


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
    replacement: list[ServerProcess] = []
    # The restart happens while the clients wait: they retry with backoff until it is up.
    thread = threading.Thread(target=lambda: replacement.append(restart(server, 0.5)))
    thread.start()
    try:
        time.sleep(0.2)  # the old server is gone by now
        for name, broker in policies.items():
            after = broker.infer({**observation(0), "seed": 1})  # a replanning step
            assert after["replanned"], name
            np.testing.assert_array_equal(after["actions"], before[name][0]["actions"])
    finally:
        thread.join(timeout=30)
        for broker in policies.values():
            broker.close()
        for process in replacement:
            process.stop()
