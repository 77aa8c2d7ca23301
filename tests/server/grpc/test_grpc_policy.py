"""``geco.v1.PolicyService`` against the real server: Infer, a StreamInfer episode,
GetMetadata, the same answers as the HTTP API, and malformed tensors refused."""

from __future__ import annotations

import json
import threading

import grpc
import numpy as np
import pytest
from grpc_support import (
    ACTION_DIM,
    CALL_TIMEOUT_S,
    HORIZON,
    MODEL,
    ServerProcess,
    actions_of,
    code_of,
    infer_request,
    metric_value,
    native_http_infer,
    prompt,
    state,
    tensor,
)

from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client.proto.geco.v1 import policy_pb2 as pb


def test_infer_answers_every_field(server: ServerProcess) -> None:
    stub = server.policy_stub()
    response = stub.Infer(
        infer_request(1, request_id="r1", seed=7, return_trace=True), timeout=CALL_TIMEOUT_S
    )
    actions = actions_of(response)
    assert response.id == "r1"
    assert response.actions.dtype == "float32"
    assert actions.shape == (HORIZON, ACTION_DIM) and np.isfinite(actions).all()
    assert response.nfe >= 1 and len(response.residual_norms) == response.nfe
    assert response.ood_score >= 0 and isinstance(response.ood, bool)
    assert response.model == MODEL and response.version
    assert response.seed == 7
    assert response.timing.server_infer_ms >= response.timing.policy_infer_ms > 0
    assert not response.timing.HasField("prev_total_ms")


def test_infer_equals_the_http_api_for_the_same_seed(server: ServerProcess) -> None:
    stub = server.policy_stub()
    for label in range(3):
        response = stub.Infer(infer_request(label, seed=100 + label), timeout=CALL_TIMEOUT_S)
        native = native_http_infer(server, label, seed=100 + label)
        np.testing.assert_array_equal(
            actions_of(response), np.asarray(native["actions"], dtype=np.float32)
        )
        assert response.nfe == native["nfe"]
        assert response.converged == native["converged"] and response.ood == native["ood"]
        assert response.ood_score == pytest.approx(native["ood_score"])


def test_stream_episode_answers_in_order_with_ids(server: ServerProcess) -> None:
    stub = server.policy_stub()
    steps = 12

    def episode():
        for step in range(steps):
            yield infer_request(step, request_id=f"step-{step}", seed=step)
        # a bad request mid-episode is answered in-band; the stream goes on
        yield pb.InferRequest(id="bad", model=MODEL, prompt=prompt(0))
        yield infer_request(0, request_id="after-bad", seed=0)

    answers = list(stub.StreamInfer(episode(), timeout=CALL_TIMEOUT_S))
    ids = [a.id for a in answers]
    assert ids == [f"step-{s}" for s in range(steps)] + ["bad", "after-bad"]
    for a in answers[:steps]:
        assert a.WhichOneof("result") == "response"
        assert actions_of(a.response).shape == (HORIZON, ACTION_DIM)
    assert all(a.response.timing.HasField("prev_total_ms") for a in answers[1:steps])
    bad = answers[steps]
    assert bad.WhichOneof("result") == "error"
    assert bad.error.code == "INVALID_ARGUMENT" and bad.error.key == STATE_KEY
    # Same seed, same observation: the same actions, on the stream as in a unary call. Not
    # bit for bit: a stream's pipelined requests may share a batch, and a batched matmul
    # rounds differently from a single row's.
    first = actions_of(answers[0].response)
    np.testing.assert_allclose(actions_of(answers[-1].response), first, atol=1e-5)
    unary = stub.Infer(infer_request(0, seed=0), timeout=CALL_TIMEOUT_S)
    np.testing.assert_allclose(actions_of(unary), first, atol=1e-5)
    text = server.metrics_text()
    ok = metric_value(text, "geco_requests_total", transport="grpc_stream", outcome="ok")
    assert ok >= steps + 1


def test_get_metadata(server: ServerProcess) -> None:
    meta = server.policy_stub().GetMetadata(pb.GetMetadataRequest(), timeout=CALL_TIMEOUT_S)
    assert meta.model == MODEL and meta.default_model == MODEL and list(meta.models) == [MODEL]
    assert meta.action.horizon == HORIZON and meta.action.dim == ACTION_DIM
    keys = {f.key: f for f in meta.observation}
    assert keys[STATE_KEY].dtype == "float32" and list(keys[STATE_KEY].shape) == [2]
    assert keys[PROMPT_KEY].kind == "prompt"
    assert json.loads(meta.json)["action_horizon"] == HORIZON
    # The toy model: the plain norm, no episode test (the bundled MT10 model's is checked in
    # tests/server/runtime/test_repository.py).
    assert meta.ood.score == "norm" and not meta.ood.episode_test
    assert json.loads(meta.json)["ood"]["episode"] is None
    # How the model wants to be called: the toy checkpoint was not tuned for warm replanning.
    assert (meta.replanning.mode, meta.replanning.steps_per_call) == ("cold", 2)
    assert list(meta.replanning.calibrated_kinds) == []
    assert json.loads(meta.json)["replanning"]["mode"] == "cold"
    missing = server.policy_stub().GetMetadata
    assert code_of(lambda: missing(pb.GetMetadataRequest(model="nope"), timeout=5)) == (
        grpc.StatusCode.NOT_FOUND
    )


def _malformed() -> dict[str, pb.InferRequest]:
    good = state(0)

    def with_state(t: pb.Tensor) -> pb.InferRequest:
        return pb.InferRequest(model=MODEL, observation={STATE_KEY: t}, prompt=prompt(0))

    return {
        "byte length": with_state(pb.Tensor(dtype="float32", shape=[2], data=b"\0" * 7)),
        "billions of elements": with_state(
            pb.Tensor(dtype="float32", shape=[50_000, 50_000, 4], data=good.tobytes())
        ),
        "overflowing shape": with_state(
            pb.Tensor(dtype="float64", shape=[2**62, 2**62], data=b"\0" * 16)
        ),
        "negative dimension": with_state(pb.Tensor(dtype="float32", shape=[-2], data=b"")),
        "unknown dtype": with_state(pb.Tensor(dtype="complex64", shape=[2], data=b"\0" * 16)),
        "wrong shape": with_state(tensor(np.zeros(3, np.float32))),
        "unknown key": pb.InferRequest(
            model=MODEL,
            observation={STATE_KEY: tensor(good), "observation/wrist": tensor(good)},
            prompt=prompt(0),
        ),
        "missing state": pb.InferRequest(model=MODEL, prompt=prompt(0)),
        "bad parameter": infer_request(0, max_steps=0),
    }


def test_malformed_tensors_are_invalid_argument_while_others_are_served(
    server: ServerProcess,
) -> None:
    stub = server.policy_stub()
    good_stub = server.policy_stub()
    stop = threading.Event()
    served: list[bool] = []

    def good_client() -> None:
        while not stop.is_set() and len(served) < 500:
            response = good_stub.Infer(infer_request(1, seed=1), timeout=CALL_TIMEOUT_S)
            served.append(response.actions.shape == [HORIZON, ACTION_DIM])

    thread = threading.Thread(target=good_client)
    thread.start()
    try:
        for name, request in _malformed().items():
            try:
                stub.Infer(request, timeout=CALL_TIMEOUT_S)
            except grpc.RpcError as exc:
                assert exc.code() == grpc.StatusCode.INVALID_ARGUMENT, (name, exc.details())
                assert "Traceback" not in (exc.details() or "")
            else:
                pytest.fail(f"{name}: accepted")
    finally:
        stop.set()
        thread.join(timeout=30)
    assert served and all(served)
    # the server is still fine
    assert stub.Infer(infer_request(2), timeout=CALL_TIMEOUT_S).nfe >= 1


def test_error_key_trailer_names_the_key(server: ServerProcess) -> None:
    stub = server.policy_stub()
    bad = pb.InferRequest(
        model=MODEL,
        observation={STATE_KEY: pb.Tensor(dtype="float32", shape=[2], data=b"\0")},
        prompt=prompt(0),
    )
    with pytest.raises(grpc.RpcError) as info:
        stub.Infer(bad, timeout=CALL_TIMEOUT_S)
    trailers = dict(info.value.trailing_metadata() or ())
    assert trailers.get("geco-error-key") == STATE_KEY
    assert STATE_KEY in info.value.details()


def test_unknown_model_is_not_found(server: ServerProcess) -> None:
    request = infer_request(0)
    request.model = "nope"
    stub = server.policy_stub()
    assert code_of(lambda: stub.Infer(request, timeout=5)) == grpc.StatusCode.NOT_FOUND


def test_messages_beyond_what_the_models_can_need_are_refused_unparsed(
    server: ServerProcess,
) -> None:
    # The receive limit is what the served models' specs can need (codec/limits.py: here a
    # [2] state and a prompt, times --max-batch-size OIP rows), not --max-request-bytes: a
    # 6 MB message is refused by size before protobuf parses it. A camera model's limit is
    # larger (tests/server/codec/test_limits.py).
    big = np.zeros(1_500_000, np.float32)
    request = pb.InferRequest(model=MODEL, observation={STATE_KEY: tensor(big)}, prompt=prompt(0))
    stub = server.policy_stub()
    with pytest.raises(grpc.RpcError) as info:
        stub.Infer(request, timeout=CALL_TIMEOUT_S)
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, info.value.details()
    assert "larger than max" in info.value.details()
    # Within the limit, a wrong shape is read and refused for its shape.
    wrong = np.zeros(64, np.float32)
    request = pb.InferRequest(model=MODEL, observation={STATE_KEY: tensor(wrong)}, prompt=prompt(0))
    with pytest.raises(grpc.RpcError) as info:
        stub.Infer(request, timeout=CALL_TIMEOUT_S)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
    assert "shape" in info.value.details()


def test_bytes_that_are_not_protobuf_are_invalid_argument(server: ServerProcess) -> None:
    channel = server.channel()
    garbage = b"\xff\xff\xff\xff not protobuf"
    for method in ("/geco.v1.PolicyService/Infer", "/inference.GRPCInferenceService/ModelInfer"):
        call = channel.unary_unary(method)
        with pytest.raises(grpc.RpcError) as info:
            call(garbage, timeout=5)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
    stream = channel.stream_stream(
        "/geco.v1.PolicyService/StreamInfer",
        response_deserializer=pb.StreamInferResponse.FromString,
    )
    good = infer_request(0, request_id="good").SerializeToString()
    answers = list(stream(iter([good, garbage, good]), timeout=CALL_TIMEOUT_S))
    assert [a.WhichOneof("result") for a in answers] == ["response", "error", "response"]
    assert answers[1].error.code == "INVALID_ARGUMENT"
