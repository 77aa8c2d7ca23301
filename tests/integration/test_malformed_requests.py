"""Malformed requests get the exact status, name the offending key, and disturb no one else.

The served stack in process (``tests/inprocess.py``): HTTP through starlette's TestClient,
openpi's WebSocket as in-memory sessions. A good client (its own thread, its own WebSocket
session) keeps planning on the same service during the whole table: every test gives it a few
turns, which it plans while the test sends its malformed requests; the last test checks it was
answered every time and still is. What needs a socket — uvicorn refusing a WebSocket frame over
the size limit at its header, the stock openpi client reading an error frame — runs on a real
server (``real_server``).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client
from inprocess import InProcessServer
from server_harness import wait_for

from geco.toy import PROMPT_KEY, STATE_KEY
from geco_client import msgpack_numpy

from .support import (
    MODEL,
    ServerFactory,
    ServerProcess,
    assert_actions,
    error_of,
    json_observation,
    observation,
    openpi_policy,
)

INFER = f"/v1/models/{MODEL}/infer"
JSON = "application/json"
MSGPACK = "application/msgpack"
SMALL_LIMIT = 2048  # --max-request-bytes of the small servers
TURNS_PER_TEST = 3  # requests the good client sends during each test


@dataclass
class Background:
    """A good openpi session that plans once per turn it is given, until stopped (bounded in
    count and time)."""

    server: InProcessServer
    given: int = 0
    answered: int = 0
    failures: list[str] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    turns: threading.Semaphore = field(default_factory=lambda: threading.Semaphore(0))
    thread: threading.Thread | None = None

    def give(self, turns: int) -> None:
        self.given += turns
        self.turns.release(turns)

    def run(self) -> None:
        deadline = time.monotonic() + 120
        try:
            with self.server.websocket("/") as session:
                assert msgpack_numpy.unpackb(session.receive_bytes())["model"] == MODEL
                for i in range(100_000):
                    if self.stop.is_set() or time.monotonic() > deadline:
                        return
                    if not self.turns.acquire(timeout=1.0):
                        continue  # no turn yet: look at `stop` again
                    session.send_bytes(msgpack_numpy.packb(observation(i, seed=i)))
                    response = msgpack_numpy.unpackb(session.receive_bytes())
                    assert_actions(response["actions"])
                    self.answered += 1
        except Exception as exc:
            self.failures.append(repr(exc))


@pytest.fixture(scope="module")
def server(toy_repository: Path) -> Iterator[InProcessServer]:
    served = InProcessServer.start(toy_repository)
    try:
        yield served
    finally:
        served.stop()


@pytest.fixture(scope="module")
def small_server(toy_repository: Path) -> Iterator[InProcessServer]:
    served = InProcessServer.start(toy_repository, "--max-request-bytes", str(SMALL_LIMIT))
    try:
        yield served
    finally:
        served.stop()


@pytest.fixture(scope="module")
def real_server(module_server_factory: ServerFactory) -> ServerProcess:
    """A real server process with the small request limit."""
    return module_server_factory("--max-request-bytes", str(SMALL_LIMIT))


@pytest.fixture(scope="module")
def background(server: InProcessServer) -> Iterator[Background]:
    good = Background(server)
    good.thread = threading.Thread(target=good.run, name="good-client", daemon=True)
    good.thread.start()
    try:
        yield good
    finally:
        good.stop.set()
        good.thread.join(timeout=10)


@pytest.fixture(autouse=True)
def _good_client_turns(background: Background) -> None:
    background.give(TURNS_PER_TEST)  # planned while this test runs


@pytest.fixture(scope="module")
def client(server: InProcessServer, background: Background) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


# --- HTTP ------------------------------------------------------------------------------------


def _json(**changes: Any) -> bytes:
    body = json_observation(0)
    for key, value in changes.items():
        key = {"state": STATE_KEY, "prompt": PROMPT_KEY}.get(key, key)
        if value is _DROP:
            del body[key]
        else:
            body[key] = value
    return json.dumps(body).encode()


_DROP = object()
GOOD_TEXT = _json().decode()


def _object_array() -> dict[bytes, Any]:
    # msgpack-numpy's own encoder refuses object arrays, so write the map by hand.
    return {b"__ndarray__": True, b"data": b"\0" * 16, b"dtype": "|O", b"shape": [2]}


# (id, body, content type, extra headers, status, key named in the error or None, text)
HTTP_CASES: list[tuple[str, bytes, str | None, dict[str, str], int, str | None, str]] = [
    ("invalid-json", b'{"prompt": ', JSON, {}, 400, None, "not valid JSON"),
    ("json-list", b"[1, 2]", JSON, {}, 400, None, "map"),
    ("json-null", b"null", JSON, {}, 400, None, "map"),
    ("empty-body", b"", JSON, {}, 400, None, "JSON"),
    ("missing-state", _json(state=_DROP), JSON, {}, 400, STATE_KEY, "missing"),
    ("missing-prompt", _json(prompt=_DROP), JSON, {}, 400, PROMPT_KEY, "missing"),
    ("unknown-key", _json(**{"observation/stat": [1, 0]}), JSON, {}, 400,
     "observation/stat", "unexpected"),
    ("typo-parameter", _json(max_step=5), JSON, {}, 400, "max_step", "unexpected"),
    ("wrong-shape", _json(state=[1.0, 0.0, 0.5]), JSON, {}, 400, STATE_KEY, "shape"),
    ("nested-shape", _json(state=[[1.0, 0.0]]), JSON, {}, 400, STATE_KEY, "shape"),
    ("nan", GOOD_TEXT.replace("[1.0, 0.0]", "[NaN, 0.0]").encode(), JSON, {}, 400,
     STATE_KEY, "NaN"),
    ("infinity", GOOD_TEXT.replace("[1.0, 0.0]", "[1.0, -Infinity]").encode(), JSON, {}, 400,
     STATE_KEY, "Inf"),
    ("overflow-to-inf", GOOD_TEXT.replace("[1.0, 0.0]", "[1e999, 0.0]").encode(), JSON, {},
     400, STATE_KEY, "Inf"),
    ("string-for-array", _json(state="1.0, 0.0"), JSON, {}, 400, STATE_KEY, "string"),
    ("map-for-array", _json(state={"x": 1.0}), JSON, {}, 400, STATE_KEY, "dtype"),
    ("null-for-array", _json(state=None), JSON, {}, 400, STATE_KEY, "dtype"),
    ("strings-in-array", _json(state=["a", "b"]), JSON, {}, 400, STATE_KEY, "dtype"),
    ("prompt-not-string", _json(prompt=5), JSON, {}, 400, PROMPT_KEY, "string"),
    ("prompt-too-long", _json(prompt="x" * 3000), JSON, {}, 400, PROMPT_KEY, "characters"),
    ("max_steps-string", _json(max_steps="5"), JSON, {}, 400, "max_steps", "integer"),
    ("max_steps-float", _json(max_steps=5.0), JSON, {}, 400, "max_steps", "integer"),
    ("max_steps-bool", _json(max_steps=True), JSON, {}, 400, "max_steps", "integer"),
    ("max_steps-0", _json(max_steps=0), JSON, {}, 400, "max_steps", "[1, 128]"),
    ("max_steps-huge", _json(max_steps=10**9), JSON, {}, 400, "max_steps", "[1, 128]"),
    ("max_steps-above-limit", _json(max_steps=129), JSON, {}, 400, "max_steps", "[1, 128]"),
    ("tolerance-negative", _json(tolerance=-1), JSON, {}, 400, "tolerance", ">= 0"),
    ("tolerance-string", _json(tolerance="0.1"), JSON, {}, 400, "tolerance", "number"),
    ("tolerance-nan", GOOD_TEXT.replace("}", ', "tolerance": NaN}').encode(), JSON, {}, 400,
     "tolerance", "finite"),
    ("seed-negative", _json(seed=-1), JSON, {}, 400, "seed", "[0, "),
    ("seed-too-big", _json(seed=2**63), JSON, {}, 400, "seed", "[0, "),
    ("seed-float", _json(seed=1.5), JSON, {}, 400, "seed", "integer"),
    ("return_trace-string", _json(return_trace="yes"), JSON, {}, 400, "return_trace",
     "true or false"),
    ("return_trace-int", _json(return_trace=1), JSON, {}, 400, "return_trace", "true or false"),
    ("timeout-0", _json(timeout=0), JSON, {}, 400, "timeout", "> 0"),
    ("timeout-negative", _json(timeout=-1), JSON, {}, 400, "timeout", "> 0"),
    ("timeout-infinity", GOOD_TEXT.replace("}", ', "timeout": Infinity}').encode(), JSON, {},
     400, "timeout", "finite"),
    ("timeout-header-text", _json(), JSON, {"X-Request-Timeout": "soon"}, 400, None,
     "X-Request-Timeout"),
    ("timeout-header-0", _json(), JSON, {"X-Request-Timeout": "0"}, 400, None,
     "X-Request-Timeout"),
    ("unsupported-content-type", _json(), "text/plain", {}, 400, None, "Content-Type"),
    ("form-content-type", b"a=1", "application/x-www-form-urlencoded", {}, 400, None,
     "Content-Type"),
    ("garbage-msgpack", b"\xc1\xc1\xc1 not msgpack", MSGPACK, {}, 400, None, "msgpack"),
    ("truncated-msgpack", msgpack_numpy.packb(observation(0))[:-3], MSGPACK, {}, 400, None,
     "msgpack"),
    ("trailing-bytes-msgpack", msgpack_numpy.packb(observation(0)) + b"\x00", MSGPACK, {}, 400,
     None, "trailing"),
    ("msgpack-list", msgpack_numpy.packb([observation(0)]), MSGPACK, {}, 400, None, "map"),
    ("msgpack-int-key", msgpack.packb({1: 2}), MSGPACK, {}, 400, None, "msgpack"),
    ("msgpack-bytes-key", msgpack.packb({b"prompt": "x"}), MSGPACK, {}, 400, None, "strings"),
    ("msgpack-object-dtype", msgpack.packb({STATE_KEY: _object_array(), PROMPT_KEY: "x"}),
     MSGPACK, {}, 400, None, "dtype"),
    ("msgpack-complex-dtype",
     msgpack_numpy.packb(observation(0, **{STATE_KEY: np.zeros(2, np.complex64)})),
     MSGPACK, {}, 400, STATE_KEY, "complex"),
    ("msgpack-string-array",
     msgpack_numpy.packb(observation(0, **{STATE_KEY: np.array(["1", "0"])})),
     MSGPACK, {}, 400, STATE_KEY, "dtype"),
    ("msgpack-shape-mismatch",
     msgpack.packb({STATE_KEY: {b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "<f4",
                                b"shape": [2]}, PROMPT_KEY: "x"}),
     MSGPACK, {}, 400, None, "bytes"),
    ("msgpack-nan",
     msgpack_numpy.packb(observation(0, **{STATE_KEY: np.array([np.nan, 0], np.float32)})),
     MSGPACK, {}, 400, STATE_KEY, "NaN"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("body", "content_type", "headers", "status", "key", "text"),
    [pytest.param(*case[1:], id=case[0]) for case in HTTP_CASES],
)
def test_http_malformed_request(
    client: httpx.Client,
    body: bytes,
    content_type: str | None,
    headers: dict[str, str],
    status: int,
    key: str | None,
    text: str,
) -> None:
    sent = dict(headers)
    if content_type is not None:
        sent["content-type"] = content_type
    response = client.post(INFER, content=body, headers=sent)
    assert response.status_code == status, response.text
    error = error_of(response)
    assert error["code"] == "INVALID_ARGUMENT"
    assert text in error["message"], error
    if key is None:
        assert "key" not in error, error
    else:
        assert error.get("key") == key, error
        assert repr(key) in error["message"] or key in error["message"], error
    # The same connection serves a good request right after.
    assert client.post(INFER, json=json_observation(1)).status_code == 200


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_oversize_body_is_413(small_server: InProcessServer, chunked: bool) -> None:
    body = _json(prompt="x" * (SMALL_LIMIT + 100))
    content: Any = iter([body[:1000], body[1000:]]) if chunked else body
    with small_server.client() as c:
        response = c.post(INFER, content=content, headers={"content-type": JSON})
        assert response.status_code == 413
        error = error_of(response)
        assert error["code"] == "INVALID_ARGUMENT"
        assert str(SMALL_LIMIT) in error["message"]
        # Just under the limit is decoded (and refused for its content, not its size).
        fits = _json(prompt="x" * 100)
        assert len(fits) < SMALL_LIMIT
        assert c.post(INFER, content=fits, headers={"content-type": JSON}).status_code == 200


def test_oversize_websocket_message_closes_only_that_connection(
    real_server: ServerProcess,
) -> None:
    with websockets.sync.client.connect(real_server.ws_url, open_timeout=10) as ws:
        ws.recv(timeout=10)
        ws.send(b"\x00" * (SMALL_LIMIT + 1))
        with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
            ws.recv(timeout=10)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1009  # message too big
    with openpi_policy(real_server) as policy:
        assert_actions(policy.infer(observation(0))["actions"])


@pytest.mark.parametrize(
    "body",
    [
        pytest.param(
            _json(state=[[1.0], [1.0, 0.0]]),
            id="ragged-state",
        ),
        pytest.param(
            b'{"prompt": ' + b"[" * 100_000 + b"]" * 100_000 + b"}",
            id="deeply-nested-json",
        ),
    ],
)
def test_http_body_that_breaks_the_decoder_is_400(server: InProcessServer, body: bytes) -> None:
    # A client of its own (on a real server, a 500 resets the connection it came on).
    with server.client() as fresh:
        response = fresh.post(INFER, content=body, headers={"content-type": JSON})
        assert response.status_code == 400, response.text
        assert error_of(response)["code"] == "INVALID_ARGUMENT"
        assert fresh.post(INFER, json=json_observation(0)).status_code == 200


def test_unknown_model_and_wrong_method(client: httpx.Client) -> None:
    assert client.post("/v1/models/nope/infer", json=json_observation(0)).status_code == 404
    assert client.get(INFER).status_code == 405


# --- WebSocket -------------------------------------------------------------------------------


def _good_frame(label: int = 0) -> bytes:
    return msgpack_numpy.packb(observation(label))


def _answer(frame: Any) -> dict[str, Any]:
    assert isinstance(frame, bytes), frame
    response = msgpack_numpy.unpackb(frame)
    assert_actions(response["actions"])
    return response


WS_CASES: list[tuple[str, bytes | str, str, str | None]] = [
    ("garbage-bytes", b"\xc1\xc1 garbage", "msgpack", None),
    ("text-frame", json.dumps(json_observation(0)), "binary", None),
    ("empty-bytes", b"", "msgpack", None),
    ("msgpack-list", msgpack_numpy.packb([1, 2]), "map", None),
    ("missing-prompt", msgpack_numpy.packb({STATE_KEY: np.zeros(2, np.float32)}), "missing",
     PROMPT_KEY),
    ("missing-state", msgpack_numpy.packb({PROMPT_KEY: "go to target 0"}), "missing",
     STATE_KEY),
    ("unknown-key", msgpack_numpy.packb(observation(0, extra=1)), "unexpected", "extra"),
    ("wrong-shape", msgpack_numpy.packb(observation(0, **{STATE_KEY: np.zeros(3)})), "shape",
     STATE_KEY),
    ("bad-parameter", msgpack_numpy.packb(observation(0, max_steps="5")), "integer",
     "max_steps"),
    ("object-dtype", msgpack.packb({STATE_KEY: _object_array(), PROMPT_KEY: "x"}), "dtype",
     None),
]  # fmt: skip


@pytest.fixture(scope="module")
def ws(server: InProcessServer, background: Background) -> Iterator[Any]:
    with server.websocket("/") as session:
        metadata = msgpack_numpy.unpackb(session.receive_bytes())
        assert metadata["model"] == MODEL
        yield session


def _send(ws: Any, frame: bytes | str) -> None:
    if isinstance(frame, str):
        ws.send_text(frame)
    else:
        ws.send_bytes(frame)


def _recv(ws: Any) -> bytes | str:
    """The next frame the session sends: text or bytes."""
    message = ws.receive()
    assert message["type"] == "websocket.send", message
    return message["text"] if message.get("text") is not None else message["bytes"]


@pytest.mark.parametrize(
    ("frame", "text", "key"), [pytest.param(*case[1:], id=case[0]) for case in WS_CASES]
)
def test_websocket_malformed_frame_gets_an_error_text_frame(
    ws: Any, frame: bytes | str, text: str, key: str | None
) -> None:
    _send(ws, frame)
    reply = _recv(ws)
    assert isinstance(reply, str), "expected an error text frame"
    assert reply.startswith("INVALID_ARGUMENT: "), reply
    assert text in reply
    if key is not None:
        assert repr(key) in reply, reply
    assert "Traceback" not in reply
    # Lock-step protocol: the same connection answers the next good request.
    ws.send_bytes(_good_frame(2))
    _answer(_recv(ws))


def test_websocket_ragged_state_is_invalid_argument(ws: Any) -> None:
    ws.send_bytes(
        msgpack_numpy.packb({STATE_KEY: [[1.0], [1.0, 0.0]], PROMPT_KEY: "go to target 0"})
    )
    reply = _recv(ws)
    ws.send_bytes(_good_frame(0))
    _answer(_recv(ws))  # the connection survives either way
    assert isinstance(reply, str) and reply.startswith("INVALID_ARGUMENT"), reply
    assert repr(STATE_KEY) in reply


def test_openpi_client_raises_runtime_error_naming_the_key(real_server: ServerProcess) -> None:
    with openpi_policy(real_server) as policy:
        with pytest.raises(RuntimeError, match="'observation/state'"):
            policy.infer({PROMPT_KEY: "go to target 0"})
        assert_actions(policy.infer(observation(1))["actions"])


# --- the good client, last -------------------------------------------------------------------


def test_zz_good_client_was_served_throughout(background: Background) -> None:
    assert background.thread is not None
    background.give(5)  # and still answered after the whole table
    wait_for(
        lambda: background.answered >= background.given or background.failures,
        30,
        "the good client to be answered on every turn",
    )
    assert not background.failures, background.failures
    assert background.thread.is_alive()
    assert background.answered == background.given >= 20, (background.answered, background.given)
