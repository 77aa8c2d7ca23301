"""A WebSocket client that sends several requests before reading any answer is served in order.

The server reads a lock-step client's socket without pausing around each message
(``geco_server.websocket.protocol``) and falls back to uvicorn's pause/resume once a second message
waits; both paths must answer every request, in the order sent.
"""

from __future__ import annotations

from websockets.sync.client import connect

from geco_client import msgpack_numpy

from .support import ServerProcess, observation

PIPELINED = 4


def test_pipelined_requests_are_all_answered_in_order(default_server: ServerProcess) -> None:
    with connect(default_server.ws_url, max_size=None, open_timeout=10) as ws:
        msgpack_numpy.unpackb(ws.recv(timeout=10))  # the metadata frame
        for seed in range(PIPELINED):
            ws.send(msgpack_numpy.packb(observation(seed, seed=100 + seed)))
        replies = [msgpack_numpy.unpackb(ws.recv(timeout=30)) for _ in range(PIPELINED)]
    assert [r["seed"] for r in replies] == [100 + s for s in range(PIPELINED)]
    for reply in replies:
        assert reply["actions"].dtype.kind == "f" and reply["nfe"] >= 1


def test_lock_step_requests_keep_being_answered(default_server: ServerProcess) -> None:
    with connect(default_server.ws_url, max_size=None, open_timeout=10) as ws:
        msgpack_numpy.unpackb(ws.recv(timeout=10))
        for seed in range(8):
            ws.send(msgpack_numpy.packb(observation(seed, seed=seed)))
            assert msgpack_numpy.unpackb(ws.recv(timeout=30))["seed"] == seed
