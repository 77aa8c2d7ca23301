"""Misbehaving clients: each is contained to its own connection, the others keep being served,
and nothing reaches the log as an unexpected error.

Covered here: disconnecting mid-request (HTTP, WebSocket, gRPC), a half-sent WebSocket frame
and a stalled HTTP header or body (slowloris), a client that never reads its replies. A
deadline passing while queued and SIGTERM under load are ``tests/integration``'s
``test_backpressure.py`` / ``test_graceful_shutdown.py`` and ``tests/server/grpc/test_grpc_ops.py``.
"""

from __future__ import annotations

import json
import socket
import struct
import threading
import time

import grpc
import pytest
from server_harness import ServerFactory, ServerProcess

from geco_client import msgpack_numpy
from geco_client.proto.geco.v1 import policy_pb2_grpc

from .wire import (
    LONG_STEPS,
    MODEL,
    everyone_is_served,
    grpc_request,
    json_obs,
    obs,
    raw_ws_handshake,
    ws_connect,
)

CLIENT_TIMEOUT_S = 2.0


@pytest.fixture(scope="module")
def server(module_server_factory: ServerFactory) -> ServerProcess:
    return module_server_factory(
        "--max-steps-limit", str(LONG_STEPS), "--client-timeout-s", str(CLIENT_TIMEOUT_S)
    )


def _assert_clean_log(server: ServerProcess) -> None:
    log = server.log()
    assert "Traceback" not in log and "unexpected error" not in log, log[-3000:]


def test_clients_that_disconnect_mid_request(server: ServerProcess) -> None:
    long = {"max_steps": LONG_STEPS, "tolerance": 0.0}
    # HTTP: the whole request sent, the socket closed before the answer.
    body = json.dumps(json_obs(0, **long)).encode()
    for _ in range(3):
        with socket.create_connection(("127.0.0.1", server.http_port), timeout=5) as sock:
            sock.sendall(
                f"POST /v1/models/{MODEL}/infer HTTP/1.1\r\nHost: x\r\n"
                f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n".encode()
                + body
            )
    # WebSocket: a request sent, the connection dropped.
    for _ in range(3):
        ws = ws_connect(server)
        ws.send(msgpack_numpy.packb(obs(0, **long)))
        ws.close()
    # gRPC: the client's deadline cancels the call mid-compute.
    with grpc.insecure_channel(server.grpc_target) as channel:
        stub = policy_pb2_grpc.PolicyServiceStub(channel)
        for _ in range(3):
            with pytest.raises(grpc.RpcError) as err:
                stub.Infer(grpc_request(0, max_steps=LONG_STEPS, tolerance=0.0), timeout=0.05)
            assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    everyone_is_served(server)
    _assert_clean_log(server)


def test_half_a_websocket_frame_then_silence_holds_only_its_own_connection(
    server: ServerProcess,
) -> None:
    stalled = raw_ws_handshake(server)
    try:
        # A masked binary frame header declaring 1000 bytes, followed by only 10 of them.
        stalled.sendall(bytes([0x82, 0x80 | 126]) + struct.pack(">H", 1000) + b"mask" + b"x" * 10)
        started = time.monotonic()
        everyone_is_served(server)
        assert time.monotonic() - started < 10
    finally:
        stalled.close()
    _assert_clean_log(server)


def test_a_stalled_http_header_is_closed_after_the_client_timeout(server: ServerProcess) -> None:
    with socket.create_connection(("127.0.0.1", server.http_port), timeout=10) as sock:
        sock.sendall(b"POST /v1/models/toy/infer HTTP/1.1\r\nHost: x\r\n")  # never finished
        started = time.monotonic()
        everyone_is_served(server)
        assert sock.recv(1024) == b""  # the server closed it
        waited = time.monotonic() - started
    assert CLIENT_TIMEOUT_S * 0.5 < waited < CLIENT_TIMEOUT_S + 5, waited


def test_a_stalled_http_body_is_408_after_the_client_timeout(server: ServerProcess) -> None:
    with socket.create_connection(("127.0.0.1", server.http_port), timeout=10) as sock:
        sock.sendall(
            b"POST /v1/models/toy/infer HTTP/1.1\r\nHost: x\r\nContent-Type: application/json"
            b'\r\nContent-Length: 500\r\n\r\n{"prompt": '
        )
        everyone_is_served(server)
        reply = b""
        for _ in range(10):  # headers and body may come in separate segments
            chunk = sock.recv(4096)
            reply += chunk
            if not chunk or b"arrive within" in reply:
                break
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
    assert b"did not arrive within" in reply


def test_a_client_that_never_reads_its_replies(server: ServerProcess) -> None:
    hog = ws_connect(server, max_size=None, close_timeout=1)
    try:
        frame = msgpack_numpy.packb(obs(0))
        for _ in range(200):  # lock-step protocol: the server answers one at a time, unread
            hog.send(frame)
        with grpc.insecure_channel(server.grpc_target) as channel:
            stream = policy_pb2_grpc.PolicyServiceStub(channel).StreamInfer(
                iter([grpc_request(0, f"r{i}") for i in range(200)]), timeout=60
            )  # the stream's replies are never read either
            started = time.monotonic()
            everyone_is_served(server, label=2)
            assert time.monotonic() - started < 10
            stream.cancel()
    finally:
        hog.close()
    _assert_clean_log(server)


def test_many_misbehaving_clients_at_once_leave_the_server_serving(server: ServerProcess) -> None:
    """Twenty half-open sockets of each kind, while a good client keeps being answered."""
    sockets: list[socket.socket] = []
    try:
        for _ in range(20):
            sock = socket.create_connection(("127.0.0.1", server.http_port), timeout=10)
            sock.sendall(b"GET /readyz HTTP/1.1\r\n")
            sockets.append(sock)
            half = raw_ws_handshake(server)
            half.sendall(b"\x82")
            sockets.append(half)
        errors: list[BaseException] = []

        def good() -> None:
            try:
                everyone_is_served(server)
            except BaseException as exc:  # reported by the main thread
                errors.append(exc)

        threads = [threading.Thread(target=good) for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert not errors, errors
    finally:
        for sock in sockets:
            sock.close()
    _assert_clean_log(server)
