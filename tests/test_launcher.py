"""``geco_server.launcher``: the one launcher of the tests and the benchmarks, on real child
processes (a stdlib HTTP server stands in for any server with a health URL)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from geco_server.launcher import LaunchError, free_ports, launch, server_command, source_env


def test_free_ports_are_distinct_and_bindable() -> None:
    import socket

    ports = free_ports(4)
    assert len(set(ports)) == 4
    for port in ports:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", port))


@pytest.mark.timeout(60)
def test_a_child_is_ready_when_its_health_url_answers_and_stops_on_sigterm(
    tmp_path: Path,
) -> None:
    (port,) = free_ports(1)
    args = [sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1"]
    child = launch(args, tmp_path / "log", http_port=port, health_path="/", cwd=tmp_path)
    try:
        assert 0 < child.wait_ready(30) < 30
    finally:
        assert child.stop() == -15  # SIGTERM ended it
    assert child.process.poll() is not None


@pytest.mark.timeout(60)
def test_a_child_that_exits_is_reported_with_its_log(tmp_path: Path) -> None:
    (port,) = free_ports(1)
    args = [sys.executable, "-c", "import sys; print('no model here'); sys.exit(3)"]
    child = launch(args, tmp_path / "log", http_port=port)
    with pytest.raises(LaunchError) as caught:
        child.wait_ready(30)
    assert caught.value.why == "exited with 3"
    assert "no model here" in str(caught.value)


@pytest.mark.timeout(60)
def test_a_child_that_never_listens_times_out(tmp_path: Path) -> None:
    (port,) = free_ports(1)
    child = launch(
        [sys.executable, "-c", "import signal; signal.pause()"], tmp_path / "l", http_port=port
    )
    try:
        with pytest.raises(LaunchError, match="not ready"):
            child.wait_ready(1.0)
    finally:
        child.stop(5)


def test_the_server_command_and_env() -> None:
    args = server_command("models", 8000, 8001, ["--threads", "1"])
    assert args[1:3] == ["-m", "geco_server.main"]
    assert args[args.index("--http-port") + 1] == "8000" and args[-2:] == ["--threads", "1"]
    env = source_env(Path("/tree"), {"X": "1"})
    assert env["PYTHONPATH"].split(":")[:3] == ["/tree", "/tree/server", "/tree/client"]
    assert env["X"] == "1" and not any(k.startswith("GECO_") for k in env)
