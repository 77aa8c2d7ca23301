"""SIGKILL and restart: clients reconnect and continue; a corrupted checkpoint in the
repository stops the start naming it, or with ``--skip-bad-models`` is reported while the rest
is served. Also the soak benchmark's bounded run (``python -m benchmarks.soak.run``)."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx
import pytest
import websockets.exceptions
from server_harness import ROOT, ServerFactory, ServerProcess, server_env

from geco_client import msgpack_numpy
from geco_client.proto.geco.v1 import policy_pb2_grpc

from .wire import MODEL, grpc_request, json_obs, obs, ws_connect


def _restart(old: ServerProcess) -> ServerProcess:
    """The same command line (same ports) started again."""
    log_path = old.log_path.with_suffix(".restarted.log")
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            old.args, cwd=ROOT, env=server_env(), stdin=subprocess.DEVNULL,
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    return ServerProcess(process, old.http_port, old.grpc_port, old.args, log_path).wait_ready()


def test_sigkill_then_restart_clients_reconnect_and_continue(server_factory: ServerFactory) -> None:
    server = server_factory()
    http = httpx.Client(base_url=server.base_url, timeout=10, trust_env=False)
    channel = grpc.insecure_channel(server.grpc_target)
    stub = policy_pb2_grpc.PolicyServiceStub(channel)
    ws = ws_connect(server)
    restarted = None
    try:
        ws.send(msgpack_numpy.packb(obs(0, seed=1)))
        assert msgpack_numpy.unpackb(ws.recv(timeout=10))["seed"] == 1
        assert http.post(f"/v1/models/{MODEL}/infer", json=json_obs(0)).status_code == 200
        assert stub.Infer(grpc_request(0, "a"), timeout=10).id == "a"

        server.signal(signal.SIGKILL)
        assert server.wait(10) == -signal.SIGKILL
        # While it is down every transport fails fast, none hangs.
        try:
            ws.send(msgpack_numpy.packb(obs(0)))
            ws.recv(timeout=5)
            raise AssertionError("the WebSocket survived SIGKILL")
        except (OSError, websockets.exceptions.ConnectionClosed):
            pass
        try:
            http.post(f"/v1/models/{MODEL}/infer", json=json_obs(0))
            raise AssertionError("HTTP answered while the server was down")
        except httpx.TransportError:
            pass

        restarted = _restart(server)
        # The same client objects (the WebSocket reopened) continue where they were.
        ws = ws_connect(restarted)
        for seed in range(2, 6):
            ws.send(msgpack_numpy.packb(obs(seed, seed=seed)))
            assert msgpack_numpy.unpackb(ws.recv(timeout=10))["seed"] == seed
            assert http.post(f"/v1/models/{MODEL}/infer", json=json_obs(seed)).status_code == 200
            reply = stub.Infer(grpc_request(seed, f"b{seed}"), timeout=10, wait_for_ready=True)
            assert reply.id == f"b{seed}"
    finally:
        ws.close()
        http.close()
        channel.close()
        if restarted is not None:
            assert restarted.stop() == 0


def _corrupt_repository(tmp_path: Path, good: Path) -> Path:
    repo = tmp_path / "repo"
    shutil.copytree(good, repo)
    shutil.copytree(good / MODEL, repo / "broken")
    weights = repo / "broken" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])  # truncated
    return repo


@pytest.mark.slow  # starts the server process itself
def test_corrupted_checkpoint_stops_the_start_naming_it(
    toy_repository: Path, tmp_path: Path
) -> None:
    repo = _corrupt_repository(tmp_path, toy_repository)
    done = subprocess.run(
        [sys.executable, "-m", "geco_server.main", "--model-repository", str(repo),
         "--http-port", "0", "--grpc-port", "0", "--log-format", "text"],
        cwd=ROOT, env=server_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr[-2000:]
    assert "'broken'" in done.stderr and "model.safetensors" in done.stderr
    assert "truncated or corrupted" in done.stderr
    assert "Traceback" not in done.stderr


def test_skip_bad_models_serves_the_rest_and_reports_it(
    server_factory: ServerFactory, toy_repository: Path, tmp_path: Path
) -> None:
    repo = _corrupt_repository(tmp_path, toy_repository)
    server = server_factory("--skip-bad-models", repository=repo)
    with server.client() as http:
        ready = http.get("/readyz").json()
        assert ready["models"] == [MODEL] and "broken" in ready["failed_models"]
        assert "model.safetensors" in ready["failed_models"]["broken"]
        assert set(http.get("/v1/models").json()["failed"]) == {"broken"}
        assert http.post(f"/v1/models/{MODEL}/infer", json=json_obs(0)).status_code == 200
        assert http.post("/v1/models/broken/infer", json=json_obs(0)).status_code == 404
    assert "skipping model broken" in server.log()


@pytest.mark.slow  # the soak benchmark starts its own server and clients
@pytest.mark.bench_smoke
def test_soak_benchmark_bounded_run(toy_repository: Path, tmp_path: Path) -> None:
    """32 clients on all five transports for 8 s, a 64-client burst, recovery: zero lost. The
    server holds 8 rows a step and 16 queued: the burst overloads it even where a busy machine
    lets the clients' threads send slowly (at the server's default 32 rows and 24 queued,
    56 requests had to be outstanding at once, and on a loaded CI machine never were)."""
    out = tmp_path / "soak"
    command = [
        sys.executable, "-m", "benchmarks.soak.run", "--model-repository", str(toy_repository),
        "--clients", "32", "--duration", "8", "--burst-clients", "64", "--burst-duration", "4",
        "--recovery-duration", "2", "--max-queue-size", "16", "--max-batch-size", "8",
        "--out", str(out),
    ]  # fmt: skip
    started = time.monotonic()
    done = subprocess.run(
        command, cwd=ROOT, env=server_env(), capture_output=True, text=True, timeout=150
    )  # within pytest's 180 s (it must take under 120 s anyway)
    report = json.loads((out / "soak.json").read_text())
    assert done.returncode == 0, (done.stdout[-3000:], report["failed"])
    soak, burst = report["phases"]["soak"], report["phases"]["overload"]
    assert soak["ok"] > 100 and soak["lost"] == soak["wrong_id"] == soak["error_5xx"] == 0
    assert all(counts.get("ok", 0) > 0 for counts in soak["by_transport"].values())
    assert burst["refused"] > 0 and burst["lost"] == 0
    assert report["rss_mib"]["growth"] < 64
    assert time.monotonic() - started < 120
