"""OpenTelemetry traces, exported by a real server to a real OTLP receiver in this test
(``otlp.py``: OTLP/HTTP protobuf and OTLP/gRPC, decoded with ``opentelemetry-proto``).

A call over HTTP, the OIP REST API, gRPC and the WebSocket keeps its caller's trace id: the
server's span of the call is the child of the caller's span (a ``traceparent`` header, or
the one ``geco_client`` sends from the current span), with its decode, queue wait, compute
and encode children and the call's attributes. Off by default: no variable, no SDK.
"""

from __future__ import annotations

import itertools
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_harness import server_env
from waiting import Unmet, wait_for

import geco_client
from geco.toy import PROMPT_KEY, STATE_KEY, label_state
from geco_server.tracing import wanted

from .otlp import GrpcReceiver, HttpReceiver, ReceivedSpan, Receiver
from .processes import Server, start_server
from .shipped import MODEL, ROOT

pytestmark = [pytest.mark.slow]
SERVER_SPAN = 2  # opentelemetry.proto.trace.v1.Span.SpanKind.SPAN_KIND_SERVER
CHILDREN = {"decode", "queue wait", "compute", "encode"}
SERVICE_NAME = "geco-trace-test"


def _obs(label: int) -> dict[str, object]:
    return {
        STATE_KEY: label_state(label % 3, 3).astype(np.float32),
        PROMPT_KEY: f"go to target {label % 3}",
    }


def _traceparent(trace_id: str, span_id: str) -> str:
    return f"00-{trace_id}-{span_id}-01"


@pytest.fixture(scope="module", params=["http/protobuf", "grpc"])
def traced(
    request: pytest.FixtureRequest,
    model_repository: Path,
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[Server, Receiver]]:
    protocol = request.param
    receiver: Receiver = HttpReceiver() if protocol == "http/protobuf" else GrpcReceiver()
    env = {
        "OTEL_TRACES_EXPORTER": "otlp",
        "OTEL_EXPORTER_OTLP_PROTOCOL": protocol,
        "OTEL_SERVICE_NAME": SERVICE_NAME,
        "OTEL_BSP_SCHEDULE_DELAY": "50",  # ms: export soon after each span
        "OTEL_TRACES_SAMPLER": "always_on",
    }
    if isinstance(receiver, HttpReceiver):
        env["OTEL_EXPORTER_OTLP_TRACES_ENDPOINT"] = receiver.url
    else:
        env["OTEL_EXPORTER_OTLP_ENDPOINT"] = receiver.url
        env["OTEL_EXPORTER_OTLP_INSECURE"] = "true"
    server = start_server(model_repository, tmp_path_factory.mktemp("traced"), env=env)
    try:
        yield server, receiver
    finally:
        server.stop()
        receiver.close()


def _spans_of(receiver: Receiver, trace_id: str) -> list[ReceivedSpan]:
    return [s for s in receiver.spans if s.trace_id == trace_id]


def _check_call(spans: list[ReceivedSpan], parent_id: str, transport: str) -> ReceivedSpan:
    """The server span of one call under ``parent_id``, with its four children."""
    calls = [s for s in spans if s.parent_span_id == parent_id and s.name == "infer"]
    assert len(calls) == 1, (transport, spans)
    call = calls[0]
    assert call.kind == SERVER_SPAN and call.service_name == SERVICE_NAME
    attributes = call.attributes
    assert attributes["geco.transport"] == transport and attributes["geco.outcome"] == "ok"
    assert attributes["geco.model"] == MODEL and attributes["geco.nfe"] >= 1, attributes
    for key in ("geco.version", "geco.ood_score", "geco.ood", "geco.warm_started"):
        assert key in attributes, (key, attributes)
    children = {s.name: s for s in spans if s.parent_span_id == call.span_id}
    assert set(children) == CHILDREN, (transport, children)
    assert children["compute"].attributes["geco.nfe"] == attributes["geco.nfe"]
    assert "geco.batching" in children["compute"].attributes
    assert children["compute"].attributes["geco.step_rows"] >= 1  # the rows it shared a step with
    for child in children.values():  # inside the call, in order
        assert call.start_ns <= child.start_ns <= child.end_ns <= call.end_ns, child
    order = [children[n] for n in ("decode", "queue wait", "compute", "encode")]
    assert all(a.end_ns <= b.start_ns for a, b in itertools.pairwise(order)), order
    return call


@pytest.mark.timeout(120)
def test_calls_keep_the_callers_trace_on_every_transport(
    traced: tuple[Server, Receiver],
) -> None:
    from opentelemetry.sdk.trace import TracerProvider

    server, receiver = traced
    tracer = TracerProvider().get_tracer("robot")  # the robot's own spans (not exported)
    callers: dict[str, tuple[str, str]] = {}  # transport → (trace id, caller's span id)

    raw = {"http": f"/v1/models/{MODEL}/infer", "oip_http": f"/v2/models/{MODEL}/infer"}
    with httpx.Client(base_url=server.base_url, timeout=30, trust_env=False) as client:
        for transport, path in raw.items():
            trace_id, span_id = np.random.default_rng().bytes(16).hex(), "00f067aa0ba902b7"
            headers = {"traceparent": _traceparent(trace_id, span_id)}
            state = label_state(0, 3).tolist()
            body: dict[str, object] = {STATE_KEY: state, PROMPT_KEY: "go to target 0"}
            if transport == "oip_http":
                body = {"inputs": [
                    {"name": STATE_KEY, "shape": [1, 2], "datatype": "FP32", "data": state},
                    {"name": PROMPT_KEY, "shape": [1], "datatype": "BYTES",
                     "data": ["go to target 0"]},
                ]}  # fmt: skip
            response = client.post(path, json=body, headers=headers)
            assert response.status_code == 200, response.text
            callers[transport] = (trace_id, span_id)

    for transport, url in (
        ("grpc", f"grpc://127.0.0.1:{server.grpc_port}"),
        ("websocket", server.ws_url),
    ):
        with tracer.start_as_current_span(f"robot step over {transport}") as span:
            context = span.get_span_context()
            policy = geco_client.connect(url, model=MODEL, timeout=30, connect_timeout=30)
            try:
                assert policy.infer(_obs(1))["model"] == MODEL
            finally:
                policy.close()
        callers[transport] = (f"{context.trace_id:032x}", f"{context.span_id:016x}")

    def arrived() -> bool | Unmet:
        missing = [
            t for t, (trace_id, _) in callers.items()
            if len(_spans_of(receiver, trace_id)) < (6 if t == "websocket" else 5)
        ]  # fmt: skip
        return not missing or Unmet(f"no spans yet of {missing}: {len(receiver.spans)} spans")

    wait_for(arrived, 30, "the calls' spans at the OTLP receiver", interval_s=0.1)
    for transport, (trace_id, parent_id) in callers.items():
        spans = _spans_of(receiver, trace_id)
        if transport == "websocket":  # the handshake's context parents the session's span
            sessions = [s for s in spans if s.name == "websocket session"]
            assert len(sessions) == 1 and sessions[0].parent_span_id == parent_id, spans
            parent_id = sessions[0].span_id
        _check_call(spans, parent_id, transport)


@pytest.mark.timeout(60)
def test_a_call_without_traceparent_is_a_root_and_a_refusal_has_its_outcome(
    traced: tuple[Server, Receiver],
) -> None:
    server, receiver = traced
    with httpx.Client(base_url=server.base_url, timeout=30, trust_env=False) as client:
        bad = client.post(f"/v1/models/{MODEL}/infer", json={PROMPT_KEY: "go to target 0"})
        assert bad.status_code == 400

    def refused() -> list[ReceivedSpan] | Unmet:
        found = [s for s in receiver.spans if s.attributes.get("geco.outcome") == "invalid"]
        return found or Unmet(f"{len(receiver.spans)} spans, none refused")

    (span,) = wait_for(refused, 30, "the refused call's span", interval_s=0.1)
    assert span.parent_span_id == "" and span.attributes["geco.transport"] == "http"


def test_off_unless_the_otel_variables_ask() -> None:
    assert not wanted({})
    assert not wanted({"OTEL_SERVICE_NAME": "x", "OTEL_TRACES_SAMPLER": "always_on"})
    assert not wanted({"OTEL_TRACES_EXPORTER": "none", "OTEL_EXPORTER_OTLP_ENDPOINT": "http://c"})
    assert not wanted({"OTEL_SDK_DISABLED": "true", "OTEL_TRACES_EXPORTER": "otlp"})
    assert wanted({"OTEL_TRACES_EXPORTER": "otlp"})
    assert wanted({"OTEL_EXPORTER_OTLP_TRACES_ENDPOINT": "http://c:4318/v1/traces"})


@pytest.mark.timeout(60)
def test_off_imports_nothing_of_the_sdk_and_a_bad_setting_is_named() -> None:
    check = (
        "import sys\n"
        "from geco_server import main, tracing\n"
        "assert tracing.setup(None, {}) is None\n"
        "loaded = [m for m in sys.modules if m.startswith('opentelemetry.sdk')]\n"
        "assert not loaded, loaded\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", check], env=server_env(), cwd=ROOT,
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "geco_server.main", "--model-repository", str(ROOT / "models"),
         "--http-port", "0", "--grpc-port", "0"],
        env={**server_env(), "OTEL_TRACES_EXPORTER": "zipkin"}, cwd=ROOT,
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "OTEL_TRACES_EXPORTER" in bad.stderr, bad.stderr
