"""``python -m benchmarks.serving.run --quick`` end to end: the smoke test of ``make bench``.

Real servers (ours in three batching modes and openpi-server's) on loopback, the stock openpi
client, recorded Meta-World rollouts. Asserts that every section ran and produced sane,
internally consistent figures — nothing about speed.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "benchmarks.serving"
TIMEOUT_S = 240


@pytest.mark.slow  # real servers and clients in processes of their own
@pytest.mark.timeout(TIMEOUT_S + 60)  # the script's own bound, then the checks
@pytest.mark.bench_smoke
def test_quick_run_writes_every_section(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", f"{PACKAGE}.run", "--quick", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=TIMEOUT_S, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    assert (tmp_path / "latency_vs_concurrency.png").stat().st_size > 1000
    markdown = (tmp_path / "RESULTS.md").read_text()
    assert "## Targets" in markdown and "openpi-server" in markdown

    transports = ("websocket", "http_msgpack", "grpc_unary", "grpc_stream", "oip_grpc")
    for kind in ("state", "image"):
        section = results["overhead"][kind]
        assert section["in_process"]["p50_ms"] > 0
        for t in transports:
            assert section[t]["n"] == section["requests"], (kind, t)
            assert section[t]["p50_ms"] > 0 and section[t]["ratio_p50"] > 0

    one = results["one_robot"]  # the floor, ours per transport, openpi-server
    variants = ("in_process", "websocket", "openpi_server", "http_geco_client", "http_msgpack",
                "grpc_unary")  # fmt: skip
    for variant in variants:
        assert one[variant]["n"] == one["requests"], variant
        assert one[variant]["throughput_rps"] > 0
    assert one["websocket_vs_openpi"]["throughput_ratio"] > 0
    assert one["in_process"]["cpu_ms"]["client"] > 0  # the floor's compute is the client's
    for variant in variants[1:]:
        low, high = one[variant]["added_paired"]["ci95_ms"]
        assert low <= one[variant]["added_paired"]["median_ms"] <= high, variant
        assert one[variant]["cpu_ms"]["server"] > 0 and one[variant]["cpu_ms"]["client"] > 0
    assert "1 robot, WebSocket throughput" in markdown and "## 6. One robot" in markdown

    peer = results["openpi"]
    assert set(peer["one_client"]) == {"openpi_server", "geco_serve"}
    for row in peer["concurrent"].values():
        for server in ("openpi_server", "geco_serve"):
            assert "errors" not in row[server], row[server]
            assert row[server]["throughput_rps"] > 0

    for row in results["batching"].values():
        for mode in ("none", "batch", "iteration"):
            assert "errors" not in row[mode], row[mode]
            assert row[mode]["n"] > 0

    adaptive = results["adaptive"]
    assert adaptive["observations"] >= 1
    calls = adaptive["per_call"]
    # Forced to K_max, every call runs exactly K_max evaluations; early exit never more.
    assert calls["geco_forced_kmax"]["mean_field_evals"] == adaptive["k_max"]
    assert calls["geco_early_exit"]["mean_field_evals"] <= adaptive["k_max"]
    batched = adaptive["batched"]
    for variant in ("geco_early_exit", "geco_forced_kmax"):
        assert batched[variant]["rows_evaluated"] == batched[variant]["sum_nfe"]
    assert batched["geco_forced_kmax"]["sum_nfe"] == adaptive["k_max"] * adaptive["observations"]

    wire = results["wire"]  # section 7: raw against encoded camera images, two links
    for link in ("loopback", "constrained"):
        for transport in ("websocket", "http_msgpack", "grpc", "oip_grpc"):
            for images in ("raw", "jpeg90", "jpeg50", "png"):
                assert wire[link][f"{transport}/{images}"]["n"] == wire["requests"]
    for transport in ("websocket", "http_msgpack", "grpc", "oip_grpc"):
        row = wire["constrained"]
        assert (
            row[f"{transport}/jpeg90"]["request_bytes"]
            < row[f"{transport}/raw"]["request_bytes"] / 5
        )
    assert "## 7. On the wire" in markdown

    footprint = results["footprint"]
    assert footprint["server_rss_mb_ready"] > 50
    assert footprint["start_to_ready_s"] > 0
    assert footprint["client"]["imports_torch"] is False


def _script_output(name: str, *args: str, timeout_s: float) -> str:
    """What ``python -m benchmarks.serving.NAME`` prints, run with ``args``; it must exit 0."""
    done = subprocess.run(
        [sys.executable, "-m", f"{PACKAGE}.{name}", *args],
        capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


@pytest.mark.slow  # a real server and the stock client in processes of their own
@pytest.mark.timeout(180)
@pytest.mark.bench_smoke
def test_fast_path_benchmark_pairs_the_two_reply_paths() -> None:
    out = _script_output("fast_path", "--requests", "12", timeout_s=150)
    for transport in ("websocket", "http"):
        assert f"| {transport}, reply from the worker |" in out
        assert f"| {transport}, reply from the loop |" in out
        assert f"{transport}: worker − loop, paired per seed:" in out


@pytest.mark.slow  # three servers in processes of their own
@pytest.mark.timeout(120)
@pytest.mark.bench_smoke
def test_ws_servers_benchmark_measures_each_websocket_layer() -> None:
    out = _script_output("ws_servers", "--requests", "20", timeout_s=90)
    for server in ("uvicorn-raw", "uvicorn-starlette", "websockets"):
        assert f"| {server} |" in out
