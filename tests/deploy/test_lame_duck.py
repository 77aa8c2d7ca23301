"""``--lame-duck-s``: after SIGTERM a real server turns unready on every probe while it still
answers every transport, then drains as without it and exits 0; a second signal ends the
phase at once."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from waiting import Unmet, wait_for

import geco_client
from geco.toy import PROMPT_KEY, STATE_KEY, label_state
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb
from geco_client.proto.inference import grpc_inference_pb2_grpc as oip_grpc

from .processes import grpc_health, start_server
from .shipped import MODEL

pytestmark = [pytest.mark.slow]
#: Long enough for the calls below on a loaded machine; the test checks they all came in it.
LAME_DUCK_S = 6.0


def _oip_ready(port: int) -> tuple[bool, bool]:
    """The Open Inference Protocol's gRPC ServerReady and ModelReady."""
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = oip_grpc.GRPCInferenceServiceStub(channel)
        server = stub.ServerReady(oip_pb.ServerReadyRequest(), timeout=10).ready
        model = stub.ModelReady(oip_pb.ModelReadyRequest(name=MODEL), timeout=10).ready
    return server, model


def _obs(label: int) -> dict[str, object]:
    return {STATE_KEY: label_state(label % 3, 3).astype(np.float32), PROMPT_KEY: "go to target 0"}


@pytest.mark.timeout(120)
def test_lame_duck_is_unready_but_serving_then_drains(
    model_repository: Path, tmp_path: Path
) -> None:
    server = start_server(model_repository, tmp_path, "--lame-duck-s", str(LAME_DUCK_S))
    session = geco_client.connect(f"{server.ws_url}", model=MODEL, timeout=30)
    try:
        assert session.infer(_obs(0))["model"] == MODEL
        server.signal(signal.SIGTERM)
        server.wait_log("lame duck for")
        with httpx.Client(base_url=server.base_url, timeout=10, trust_env=False) as client:

            def unready() -> bool | Unmet:
                probes = {
                    path: client.get(path).status_code
                    for path in ("/readyz", "/v2/health/ready", f"/v2/models/{MODEL}/ready")
                }
                health = grpc_health(server.grpc_port)
                oip = _oip_ready(server.grpc_port)
                ok = (
                    set(probes.values()) == {503}
                    and health == "NOT_SERVING"
                    and oip == (False,) * 2
                )
                return ok or Unmet(f"{probes} {health} OIP ServerReady/ModelReady {oip}")

            wait_for(unready, 5, "every readiness probe to say not ready")
            assert client.get("/healthz").status_code == 200  # alive all the same
            body = {STATE_KEY: label_state(1, 3).tolist(), PROMPT_KEY: "go to target 1"}
            assert client.post(f"/v1/models/{MODEL}/infer", json=body).status_code == 200
        for url in (f"grpc://127.0.0.1:{server.grpc_port}", server.ws_url):
            fresh = geco_client.connect(url, model=MODEL, timeout=30, connect_timeout=10)
            try:
                assert fresh.infer(_obs(2))["model"] == MODEL, url
            finally:
                fresh.close()
        assert session.infer(_obs(1))["model"] == MODEL  # the session opened before SIGTERM
        assert "lame duck over" not in server.log(), "the calls above came after the phase"
        code = server.wait(LAME_DUCK_S + 30)
    finally:
        session.close()
        server.stop()
    assert code == 0, server.log()[-3000:]
    assert "lame duck over: draining in-flight requests" in server.log()


@pytest.mark.timeout(120)
def test_a_second_signal_ends_the_lame_duck_phase(model_repository: Path, tmp_path: Path) -> None:
    server = start_server(model_repository, tmp_path, "--lame-duck-s", "600")
    try:
        server.signal(signal.SIGTERM)
        server.wait_log("lame duck for")
        started = time.monotonic()
        server.signal(signal.SIGTERM)
        code = server.wait(30)
        took = time.monotonic() - started
    finally:
        server.stop()
    assert code == 0 and took < 30, (code, took)
    assert "lame duck over: draining" in server.log()
