"""One client cannot stall the others: a good robot keeps its latency while hostile clients
send bodies shaped to be expensive to decode, yet within ``--max-request-bytes``, on every
transport; and every such body is refused naming the limit it broke.

The good client is a stock openpi ``WebsocketClientPolicy`` making one call at a time; its
p99 under each attack is compared with its own p99 alone, measured on the same server in this
module (never an absolute time): at most ``FACTOR`` times it plus ``SLACK_MS`` for CI noise.
Before the decode limits (``codec/limits.py``) each of these bodies held the event loop for
0.1–0.5 s, so every good call waited that long.

The attackers run in a process of their own (``hostile.py``); where the machine has two cores
or more, they are pinned to one and the server and the good client to another, so what is
measured is the server's cost, not the CPU the attackers burn themselves.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from server_harness import ServerFactory, ServerProcess, server_env

from geco.toy import PROMPT_KEY, STATE_KEY, label_state
from geco_server.codec.limits import DecodeLimits
from geco_server.runtime.repository import load_repository
from geco_server.runtime.settings import ServerSettings

MODEL = "toy"
HOSTILE = Path(__file__).with_name("hostile.py")
HOSTILE_CLIENTS = 4
CALLS = 100
FACTOR, SLACK_MS = 3.0, 50.0
READY_TIMEOUT_S = 30.0

# attack → (answers counted as refusals, text the first refusal must hold)
ATTACKS: dict[str, tuple[set[str], str]] = {
    "http_msgpack": ({"400"}, "exceeds the limit of"),
    "http_json": ({"400"}, "exceeds the limit of"),
    "websocket": ({"close 1009", "close 0"}, "exceeds limit"),  # refused at the frame header
    "oip_json": ({"400"}, "exceeds the limit of"),
    "oip_binary": ({"400"}, "exceeds the limit of"),
    "grpc": ({"INVALID_ARGUMENT"}, "exceed the limit of"),
    "oip_grpc": ({"INVALID_ARGUMENT"}, "exceed the limit of"),
}


@pytest.fixture(scope="module")
def cores() -> tuple[set[int], set[int]] | None:
    """(server and good client, attackers), or None on a one-core machine."""
    cpus = sorted(os.sched_getaffinity(0))
    return ({cpus[0]}, set(cpus[1:])) if len(cpus) >= 2 else None


@pytest.fixture(scope="module")
def server(
    module_server_factory: ServerFactory, cores: tuple[set[int], set[int]] | None
) -> ServerProcess:
    server = module_server_factory()
    if cores is not None:
        os.sched_setaffinity(server.pid, cores[0])
    return server


@pytest.fixture(scope="module")
def grpc_limit(toy_repository: Path) -> int:
    repository = load_repository(toy_repository)
    return DecodeLimits.for_models(repository.metadata, ServerSettings()).grpc_message_bytes


@contextlib.contextmanager
def pinned(cpus: set[int] | None) -> Iterator[None]:
    before = os.sched_getaffinity(0)
    if cpus:
        os.sched_setaffinity(0, cpus)
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def good_latencies(server: ServerProcess, calls: int = CALLS) -> list[float]:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    policy = WebsocketClientPolicy("127.0.0.1", server.port)
    try:
        observation = {STATE_KEY: label_state(0, 3), PROMPT_KEY: "go to target 0"}
        for _ in range(3):
            policy.infer(observation)
        latencies = []
        for i in range(calls):
            started = time.perf_counter()
            policy.infer({**observation, "seed": i})
            latencies.append((time.perf_counter() - started) * 1e3)
        return latencies
    finally:
        policy._ws.close()


def p99(values: list[float]) -> float:
    return float(np.percentile(values, 99))


@pytest.fixture(scope="module")
def baseline(server: ServerProcess, cores: tuple[set[int], set[int]] | None) -> float:
    with pinned(cores[0] if cores else None):
        return p99(good_latencies(server))


@contextlib.contextmanager
def attackers(
    server: ServerProcess, attack: str, grpc_limit: int, cpus: set[int] | None
) -> Iterator[dict[str, Any]]:
    """The hostile process sending ``attack`` from its first answer on; its report after."""
    args = [sys.executable, str(HOSTILE), attack, str(server.http_port), str(server.grpc_port),
            MODEL, str(HOSTILE_CLIENTS), str(grpc_limit)]  # fmt: skip
    process = subprocess.Popen(
        args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=server_env(), text=True
    )
    report: dict[str, Any] = {}
    try:
        if cpus:
            os.sched_setaffinity(process.pid, cpus)
        assert process.stdout is not None and process.stdin is not None
        readable, _, _ = select.select([process.stdout], [], [], READY_TIMEOUT_S)
        assert readable and process.stdout.readline().strip() == "ready", "no hostile answer"
        yield report
        process.stdin.close()  # the attackers stop
        out = process.stdout.read()
        process.wait(timeout=60)
        report.update(json.loads(out.strip().splitlines()[-1]))
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=10)


@pytest.mark.parametrize("attack", list(ATTACKS))
def test_a_good_client_keeps_its_latency_and_the_attack_is_refused_naming_the_limit(
    server: ServerProcess,
    baseline: float,
    grpc_limit: int,
    cores: tuple[set[int], set[int]] | None,
    attack: str,
) -> None:
    refusals, named = ATTACKS[attack]
    hostile_cpus, good_cpus = (cores[1], cores[0]) if cores else (None, None)
    with attackers(server, attack, grpc_limit, hostile_cpus) as report, pinned(good_cpus):
        latencies = good_latencies(server)
    bound = FACTOR * baseline + SLACK_MS
    hostile_p99 = p99(report["latencies"]) if report["latencies"] else float("nan")
    hostile_n = len(report["latencies"])
    print(f"{attack}: good p99 {p99(latencies):.1f} ms (baseline {baseline:.1f}, bound "
          f"{bound:.1f}); {hostile_n} hostile, p99 {hostile_p99:.1f} ms")  # fmt: skip
    assert p99(latencies) <= bound, (
        f"{attack}: the good client's p99 {p99(latencies):.1f} ms > {bound:.1f} ms "
        f"(baseline p99 {baseline:.1f} ms); hostile outcomes {report['outcomes']}"
    )
    assert report["latencies"], report
    assert set(report["outcomes"]) <= refusals, report["outcomes"]
    assert report["first"] and named in report["first"][0], report["first"]


def test_structures_under_the_byte_caps_are_refused_while_parsing_naming_the_limit(
    server: ServerProcess, grpc_limit: int
) -> None:
    # A frame under the WebSocket limit holding a map of 1000 keys: refused in-band at the
    # map's header, the connection kept.
    with attackers(server, "websocket_in_band", grpc_limit, None) as report:
        pass
    assert set(report["outcomes"]) == {"text"}, report["outcomes"]
    message = report["first"][0]
    assert message.startswith("INVALID_ARGUMENT: frame: a map of 1000 entries exceeds the limit")
    assert f"for model {MODEL!r}" in message
