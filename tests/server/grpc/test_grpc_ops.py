"""Operations over gRPC against the real server: health, reflection, deadlines, overload,
the API key, TLS and the drain on SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from grpc_support import (
    API_KEY,
    CALL_TIMEOUT_S,
    LONG_STEPS,
    MODEL,
    ROOT,
    ServerFactory,
    ServerProcess,
    code_of,
    infer_request,
    oip_request,
    server_env,
    wait_for,
)
from tritonclient.utils import InferenceServerException

from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb

SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING
#: The request that holds the drain open must still be computing after the drain's checks
#: (a few calls): twice the long request, a margin for a loaded machine.
DRAIN_HOLD_STEPS = 2 * LONG_STEPS


def _long(request_id: str = "long", steps: int = LONG_STEPS) -> pb.InferRequest:
    return infer_request(0, request_id=request_id, max_steps=steps, tolerance=0.0, seed=1)


def test_health_check_serving(server: ServerProcess) -> None:
    health = health_pb2_grpc.HealthStub(server.channel())
    for name in ("", "geco.v1.PolicyService", "inference.GRPCInferenceService"):
        answer = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
        assert answer.status == SERVING, name
    unknown = health_pb2.HealthCheckRequest(service="no.Such")
    assert code_of(lambda: health.Check(unknown, timeout=5)) == grpc.StatusCode.NOT_FOUND


def test_reflection_lists_the_services(server: ServerProcess) -> None:
    stub = reflection_pb2_grpc.ServerReflectionStub(server.channel())
    request = reflection_pb2.ServerReflectionRequest(list_services="")
    (answer,) = list(stub.ServerReflectionInfo(iter([request]), timeout=5))
    names = {s.name for s in answer.list_services_response.service}
    assert {
        "geco.v1.PolicyService",
        "inference.GRPCInferenceService",
        "grpc.health.v1.Health",
        "grpc.reflection.v1alpha.ServerReflection",
    } <= names
    symbol = reflection_pb2.ServerReflectionRequest(file_containing_symbol="geco.v1.PolicyService")
    (answer,) = list(stub.ServerReflectionInfo(iter([symbol]), timeout=5))
    assert answer.file_descriptor_response.file_descriptor_proto


def _occupy(server: ServerProcess, stub, name: str = "long", steps: int = LONG_STEPS):
    """A long request on the worker (the limits server computes one at a time), seen computing."""
    before = server.progress(MODEL)
    busy = stub.Infer.future(_long(name, steps), timeout=60)
    server.wait_computing(before, MODEL)
    return busy


def _deadlines(server: ServerProcess, transport: str) -> float:
    # No such series before the server's first deadline: none yet.
    return server.metric(
        "geco_requests_total", transport=transport, outcome="deadline", default=0.0
    )


def test_deadline_exceeded_while_the_worker_is_busy(limits_server: ServerProcess) -> None:
    stub, oip = limits_server.policy_stub(), limits_server.oip_stub()
    limits_server.wait_idle(MODEL)
    before = _deadlines(limits_server, "grpc"), _deadlines(limits_server, "oip_grpc")
    # The server's own verdict: the timeout_s parameter passes while the request is queued,
    # long before the call's deadline, and the server answers DEADLINE_EXCEEDED itself.
    busy = _occupy(limits_server, stub)
    with pytest.raises(grpc.RpcError) as info:
        stub.Infer(infer_request(1, timeout_s=0.05), timeout=30)
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "deadline" in info.value.details().lower()
    assert busy.result().nfe == LONG_STEPS
    # The Open Inference Protocol's timeout parameter (microseconds) does the same.
    busy = _occupy(limits_server, stub)
    with pytest.raises(grpc.RpcError) as info:
        oip.ModelInfer(oip_request(1, timeout=50_000), timeout=30)
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert busy.result().nfe == LONG_STEPS
    assert _deadlines(limits_server, "grpc") >= before[0] + 1
    assert _deadlines(limits_server, "oip_grpc") >= before[1] + 1
    # The call's own short deadline: DEADLINE_EXCEEDED on time, the worker still busy.
    busy = _occupy(limits_server, stub)
    started = time.monotonic()
    assert code_of(lambda: stub.Infer(infer_request(1), timeout=0.1)) == (
        grpc.StatusCode.DEADLINE_EXCEEDED
    )
    assert time.monotonic() - started < 2.0
    assert not busy.done()
    assert busy.result().nfe == LONG_STEPS


def test_resource_exhausted_on_a_full_queue(limits_server: ServerProcess) -> None:
    stub = limits_server.policy_stub()
    limits_server.wait_idle(MODEL)
    started = time.monotonic()
    calls = [stub.Infer.future(_long(f"long-{i}"), timeout=60) for i in range(4)]
    done_at: dict[int, float] = {}  # when each call ended, not when this loop reads it
    for i, call in enumerate(calls):
        call.add_done_callback(lambda _, i=i: done_at.setdefault(i, time.monotonic()))
    codes = []
    for i, call in enumerate(calls):
        try:
            call.result()
            codes.append(grpc.StatusCode.OK)
        except grpc.RpcError as exc:
            codes.append(exc.code())
            if exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                assert "queued" in exc.details()
                assert done_at[i] - started < 5.0
                assert "retry-after" in dict(exc.trailing_metadata() or ())
    # one computing, one queued, the rest refused at once
    assert codes.count(grpc.StatusCode.RESOURCE_EXHAUSTED) >= 2, codes
    assert codes.count(grpc.StatusCode.OK) >= 1, codes
    assert stub.Infer(infer_request(0), timeout=CALL_TIMEOUT_S).nfe >= 1


def test_api_key_over_tls(secure_server: ServerProcess) -> None:
    stub = secure_server.policy_stub()
    good = (("authorization", f"Api-Key {API_KEY}"),)
    for metadata in [(), (("authorization", "Api-Key wrong"),), (("authorization", "nonsense"),)]:
        assert code_of(lambda m=metadata: stub.Infer(infer_request(0), metadata=m, timeout=5)) == (
            grpc.StatusCode.UNAUTHENTICATED
        )
    assert code_of(lambda: list(stub.StreamInfer(iter([infer_request(0)]), timeout=5))) == (
        grpc.StatusCode.UNAUTHENTICATED
    )
    assert stub.Infer(infer_request(0), metadata=good, timeout=CALL_TIMEOUT_S).nfe >= 1
    bearer = (("authorization", f"Bearer {API_KEY}"),)
    assert stub.GetMetadata(pb.GetMetadataRequest(), metadata=bearer, timeout=5).model == MODEL
    oip = secure_server.oip_stub()
    assert code_of(lambda: oip.ModelInfer(oip_request(0), timeout=5)) == (
        grpc.StatusCode.UNAUTHENTICATED
    )
    assert oip.ModelInfer(oip_request(0), metadata=good, timeout=CALL_TIMEOUT_S).outputs
    # probes need no key
    assert oip.ServerReady(oip_pb.ServerReadyRequest(), timeout=5).ready
    health = health_pb2_grpc.HealthStub(secure_server.channel())
    assert health.Check(health_pb2.HealthCheckRequest(), timeout=5).status == SERVING
    # a plaintext client does not get through a TLS port
    plain = grpc.insecure_channel(secure_server.grpc_target)
    try:
        assert (
            code_of(
                lambda: health_pb2_grpc.HealthStub(plain).Check(
                    health_pb2.HealthCheckRequest(), timeout=2
                )
            )
            == grpc.StatusCode.UNAVAILABLE
        )
    finally:
        plain.close()
    # the HTTP side: OIP REST over TLS with the same key
    with secure_server.http() as http:
        assert http.get("/v2/health/ready").status_code == 200
        assert http.get(f"/v2/models/{MODEL}").status_code == 401
        meta = http.get(f"/v2/models/{MODEL}", headers={"Authorization": f"Api-Key {API_KEY}"})
        assert meta.status_code == 200 and meta.json()["name"] == MODEL
        assert isinstance(http.get("/v2").json()["error"], str)


def test_drain_health_not_serving_streams_end_unavailable(server_factory: ServerFactory) -> None:
    srv = server_factory("--batching", "none", "--max-steps-limit", str(DRAIN_HOLD_STEPS))
    stub = srv.policy_stub()
    health = health_pb2_grpc.HealthStub(srv.channel())
    assert health.Check(health_pb2.HealthCheckRequest(), timeout=5).status == SERVING
    release = threading.Event()

    def episode():
        yield infer_request(0, request_id="first")
        release.wait(20)  # then the robot idles, its stream open

    stream = stub.StreamInfer(episode(), timeout=30)
    try:
        assert next(stream).id == "first"
        busy = _occupy(srv, stub, steps=DRAIN_HOLD_STEPS)  # holds the drain open
        srv.signal(signal.SIGTERM)
        wait_for(
            lambda: health.Check(health_pb2.HealthCheckRequest(), timeout=2).status == NOT_SERVING,
            5,
            "gRPC health NOT_SERVING after SIGTERM",
        )
        assert code_of(lambda: stub.Infer(infer_request(1), timeout=5)) == (
            grpc.StatusCode.UNAVAILABLE
        )
        # the idle stream is ended at once, telling the robot to reconnect elsewhere
        assert code_of(lambda: next(stream)) == grpc.StatusCode.UNAVAILABLE
        assert not busy.done(), "the drain was over before its checks ran"
        assert busy.result().nfe == DRAIN_HOLD_STEPS  # the in-flight request finished
    finally:
        release.set()
    assert srv.process.wait(timeout=20) == 0


def test_tritonclient_http_over_tls_with_the_api_key(secure_server: ServerProcess) -> None:
    import tritonclient.http as th

    client = th.InferenceServerClient(
        secure_server.http_target, ssl=True, ssl_options={"ca_certs": str(secure_server.tls_cert)}
    )
    try:
        assert client.is_server_ready()
        with pytest.raises(InferenceServerException) as info:
            client.get_model_metadata(MODEL)
        assert info.value.status() == "401"
        key = {"authorization": f"Api-Key {API_KEY}"}
        assert client.get_model_metadata(MODEL, headers=key)["name"] == MODEL
    finally:
        client.close()


@pytest.mark.slow  # starts the server process itself
def test_tls_needs_both_files(toy_repository: Path, tls_files: tuple[Path, Path]) -> None:
    args = [sys.executable, "-m", "geco_server.main", "--model-repository", str(toy_repository)]
    done = subprocess.run(
        [*args, "--tls-cert-file", str(tls_files[0]), "--http-port", "0", "--grpc-port", "0"],
        capture_output=True,
        text=True,
        timeout=60,
        env=server_env(),
        cwd=ROOT,
    )
    assert done.returncode == 2, done.stderr[-2000:]
    assert "--tls-key-file" in done.stderr
