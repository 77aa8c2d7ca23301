"""The short version of benchmarks/rolling (rolling.py): a rolling restart behind HAProxy
loses nothing.

Three replicas — containers of the image where an engine runs, else server processes —
behind Debian's HAProxy (HTTP + WebSocket on one port, gRPC h2c on another, every replica
health-checked on ``/readyz``); two robots a transport (geco_client over ``ws://``,
``http://``, ``grpc://`` and the stock openpi client) in closed loops; each replica in turn
leaves the rotation (HAProxy ``drain``, as a terminating pod leaves a Service's endpoints),
gets SIGTERM, drains, exits 0, is started again and rejoins once ready, the next only then.
No request may be lost, no client may see an error and HAProxy may answer no 5xx; the
WebSocket robots must have reconnected (their sessions were closed by the drain, 1012).

The health-check-only variant sends no drain command: the replica gets SIGTERM in rotation,
and only its lame duck (``--lame-duck-s``: unready, still serving) lets HAProxy's failing
``/readyz`` check take it out before the drain refuses anything.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from .containers import BUILD_TIMEOUT_S
from .shipped import ROOT

sys.path.insert(0, str(ROOT / "benchmarks" / "rolling"))
import rolling

pytestmark = [
    pytest.mark.deploy,
    pytest.mark.image,  # replicas of the image where an engine runs
    pytest.mark.slow,
    # the stock openpi client connects with websockets' deprecated non-context-manager form
    pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning"),
]
CLIENTS = {"ws": 2, "http": 2, "grpc": 2, "openpi": 2}
#: Above HAProxy's time to mark a replica down here (checks every 250 ms, one failure: 0.22 to
#: 0.34 s measured, benchmarks/rolling), with room for a loaded machine.
LAME_DUCK_S = 1.0
#: (drain command before SIGTERM, the replicas' flags)
VARIANTS = {
    "drain-aware": (True, []),
    "health-check-only": (False, ["--lame-duck-s", str(LAME_DUCK_S)]),
}


@pytest.fixture(params=list(VARIANTS))
def variant(request: pytest.FixtureRequest) -> tuple[bool, list[str]]:
    return VARIANTS[request.param]


@pytest.fixture
def replicas(
    request: pytest.FixtureRequest, tmp_path: Path, variant: tuple[bool, list[str]]
) -> Iterator[list[rolling.Replica]]:
    if rolling.haproxy_binary() is None:
        pytest.skip("no haproxy (Debian's package; .ci/run installs it)")
    from engine import find_engine  # deploy/image, on sys.path through rolling

    engine = find_engine()
    flags = variant[1]
    if engine is not None:
        image = request.getfixturevalue("image")
        made = rolling.make_replicas("container", 3, tmp_path, engine, image.tag, flags)
    else:
        made = rolling.make_replicas("process", 3, tmp_path, None, "", flags)
    try:
        for replica in made:
            replica.start()
        for replica in made:
            replica.wait_ready()
        yield made
    finally:
        for replica in made:
            replica.remove()


@pytest.mark.timeout(int(BUILD_TIMEOUT_S) + 400)
def test_rolling_restart_behind_haproxy_loses_nothing(
    replicas: list[rolling.Replica], tmp_path: Path, variant: tuple[bool, list[str]]
) -> None:
    lb = rolling.start_load_balancer(replicas, tmp_path)
    try:
        rolling.wait_until(lambda: all(lb.is_up(r.name) for r in replicas), 30, "all up")
        mode = "container" if isinstance(replicas[0], rolling.ContainerReplica) else "process"
        result = rolling.roll(
            replicas, lb, CLIENTS, steady_s=None, period_s=0.0, mode=mode, steady_answers=10,
            max_s=300, out_of_rotation_first=variant[0],
        )  # fmt: skip
    finally:
        lb.stop()
    rows = result.by_transport()
    logs = "\n".join(f"--- {r.name}\n{r.log()[-1500:]}" for r in replicas)
    report = f"{rows}\n{result.steps}\n{result.lb}\n{result.fatal}"
    print(report)
    assert not result.fatal, report
    assert [s.exit_code for s in result.steps] == [0, 0, 0], f"{report}\n{logs}"
    for transport, row in rows.items():
        assert row.sent > 0 and row.lost == 0 and row.errors == 0, (transport, report)
        assert row.during_roll.n > 0, (transport, report)  # served while it rolled
    assert result.lb["frontend_5xx"] == 0, report
    # the drained WebSocket sessions were closed, and their robots came back elsewhere
    assert rows["ws"].reconnects > 0 and rows["openpi"].reconnects > 0, report
