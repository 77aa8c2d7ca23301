"""Plain-wire helpers for the fault tests: toy requests for each transport, a raw socket
WebSocket handshake, and a probe that the server still answers everyone correctly."""

from __future__ import annotations

import base64
import os
import socket
from typing import Any

import grpc
import httpx
import numpy as np
import websockets.sync.client
from server_harness import LONG_STEPS, ServerProcess  # noqa: F401  (re-exported)

from geco.toy import PROMPT_KEY, STATE_KEY, label_state
from geco_client import msgpack_numpy
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc

MODEL = "toy"


def obs(label: int = 0, **params: Any) -> dict[str, Any]:
    return {
        STATE_KEY: label_state(label % 3, 3).astype(np.float32),
        PROMPT_KEY: f"go to target {label % 3}",
        **params,
    }


def json_obs(label: int = 0, **params: Any) -> dict[str, Any]:
    o = obs(label, **params)
    o[STATE_KEY] = o[STATE_KEY].tolist()
    return o


def grpc_request(label: int = 0, request_id: str = "", **params: Any) -> pb.InferRequest:
    state = label_state(label % 3, 3).astype("<f4")
    return pb.InferRequest(
        id=request_id,
        model=MODEL,
        observation={STATE_KEY: pb.Tensor(dtype="float32", shape=[2], data=state.tobytes())},
        prompt=f"go to target {label % 3}",
        parameters=pb.InferParameters(**params),
    )


def ws_connect(server: ServerProcess, **kwargs: Any) -> Any:
    kwargs.setdefault("open_timeout", 10)
    ws = websockets.sync.client.connect(
        f"{server.ws_url}/ws/{MODEL}", compression=None, proxy=None, **kwargs
    )
    ws.recv(timeout=10)  # metadata
    return ws


def raw_ws_handshake(server: ServerProcess) -> socket.socket:
    """A socket that has completed the WebSocket handshake (the metadata frame unread)."""
    sock = socket.create_connection(("127.0.0.1", server.http_port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET /ws/{MODEL} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    for _ in range(64):  # a handshake answer is far shorter than 64 reads of 4 KiB
        chunk = sock.recv(4096)
        assert chunk, "closed during the handshake"
        head += chunk
        if b"\r\n\r\n" in head:
            break
    assert head.startswith(b"HTTP/1.1 101"), head[:100]
    return sock


def everyone_is_served(server: ServerProcess, label: int = 1) -> None:
    """One correct answer on each of WebSocket, HTTP and gRPC, with the seed echoed."""
    with ws_connect(server) as ws:
        ws.send(msgpack_numpy.packb(obs(label, seed=11)))
        assert msgpack_numpy.unpackb(ws.recv(timeout=30))["seed"] == 11
    with httpx.Client(base_url=server.base_url, timeout=30, trust_env=False) as http:
        answer = http.post(f"/v1/models/{MODEL}/infer", json=json_obs(label, seed=12))
        assert answer.status_code == 200 and answer.json()["seed"] == 12
    with grpc.insecure_channel(server.grpc_target) as channel:
        reply = policy_pb2_grpc.PolicyServiceStub(channel).Infer(
            grpc_request(label, "probe", seed=13), timeout=30
        )
        assert reply.id == "probe" and reply.seed == 13
