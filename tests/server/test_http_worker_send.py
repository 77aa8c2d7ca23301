"""The one-request fast path over HTTP: the infer reply written by the worker thread.

The served stack in process — the toy model's scheduler and worker, the raw infer route in
front of the FastAPI app, uvicorn with the server's own HTTP protocol (``http/protocol.py``
under the header deadline of ``http/connections.py``) on loopback — and plain HTTP/1.1 clients.
"""

from __future__ import annotations

import asyncio
import http.client
import socket
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import uvicorn
from integration.support import observation as toy_observation
from waiting import async_wait_for

from geco.policy import PolicyRequest
from geco_client import msgpack_numpy
from geco_server.http.app import create_app
from geco_server.http.connections import slow_client_protocol
from geco_server.http.infer import InferRoute
from geco_server.http.protocol import WorkerReplyProtocol

pytestmark = pytest.mark.timeout(120)
WAIT_S = 10.0
MSGPACK = {"content-type": "application/msgpack"}


@pytest.fixture
def sent(record_worker_sends: Any) -> list[tuple[str, bool]]:
    """(thread, sent) of every call of the protocol's worker-thread send."""
    return record_worker_sends(WorkerReplyProtocol)


def serving(service: Any, clients: Callable[[int], Any]) -> Any:
    """Run the served HTTP stack on a free loopback port while ``clients(port)`` runs."""
    app = InferRoute(service, create_app(service))
    config = uvicorn.Config(
        app, host="127.0.0.1", port=0, http=slow_client_protocol(5.0), lifespan="off",
        log_config=None, access_log=False,
    )  # fmt: skip
    server = uvicorn.Server(config)

    async def main() -> Any:
        task = asyncio.ensure_future(server.serve())
        try:
            await async_wait_for(lambda: server.started, WAIT_S, "the server to start")
            return await asyncio.to_thread(clients, server.servers[0].sockets[0].getsockname()[1])
        finally:
            server.should_exit = True
            await asyncio.wait_for(task, WAIT_S)

    return asyncio.run(main())


def post(conn: http.client.HTTPConnection, model: str, body: bytes, **headers: str) -> Any:
    conn.request("POST", f"/v1/models/{model}/infer", body=body, headers={**MSGPACK, **headers})
    response = conn.getresponse()
    return response.status, dict(response.getheaders()), response.read()


def test_a_lone_robot_is_answered_from_the_worker_thread_as_the_loop_would(
    toy_service: Any, sent: list[tuple[str, bool]]
) -> None:
    name, policy = toy_service.model(None)
    observations = [toy_observation(i % 3, seed=i) for i in range(4)]

    def robot(port: int) -> Any:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=WAIT_S)
        try:  # one kept-alive connection, as geco_client's
            kept = [post(conn, name, msgpack_numpy.packb(o)) for o in observations]
            closing = post(conn, name, msgpack_numpy.packb(observations[0]), connection="close")
            return kept, closing
        finally:
            conn.close()

    kept, closing = serving(toy_service, robot)
    thread = f"scheduler-{name}"
    # The kept-alive requests left from the worker; "Connection: close" is the loop's to close.
    assert sent == [(thread, True)] * len(observations) + [(thread, False)]
    for obs, (status, headers, body) in zip(observations, kept, strict=True):
        assert status == 200
        assert headers["content-type"] == "application/msgpack"
        assert int(headers["content-length"]) == len(body)
        reply = msgpack_numpy.unpackb(body)
        seeded = {k: v for k, v in obs.items() if k != "seed"}
        (direct,) = policy.infer([PolicyRequest(seeded, seed=obs["seed"])])
        assert reply["nfe"] == direct.nfe
        np.testing.assert_allclose(reply["actions"], direct.actions, atol=1e-5)
    # The same headers as uvicorn writes from the loop, but for the connection's closing.
    status, loop_headers, body = closing
    assert status == 200 and loop_headers.pop("connection") == "close"
    assert set(loop_headers) == set(kept[0][1])
    assert {k: v for k, v in loop_headers.items() if k not in ("date", "content-length")} == {
        k: v for k, v in kept[0][1].items() if k not in ("date", "content-length")
    }


def test_pipelined_requests_are_answered_in_order(
    toy_service: Any, sent: list[tuple[str, bool]]
) -> None:
    name, _ = toy_service.model(None)
    bodies = [msgpack_numpy.packb(toy_observation(i, seed=i)) for i in range(3)]
    request = b"".join(
        f"POST /v1/models/{name}/infer HTTP/1.1\r\nhost: x\r\ncontent-type: application/msgpack"
        f"\r\ncontent-length: {len(b)}\r\n\r\n".encode()
        + b
        for b in bodies
    )

    def robot(port: int) -> list[Any]:
        with socket.create_connection(("127.0.0.1", port), timeout=WAIT_S) as sock:
            sock.sendall(request)  # all three before any answer
            stream = sock.makefile("rb")
            return [_response(stream) for _ in bodies]

    replies = serving(toy_service, robot)
    assert [status for status, _ in replies] == [200] * 3
    assert [msgpack_numpy.unpackb(body)["seed"] for _, body in replies] == [0, 1, 2]
    assert len(sent) == 3  # each was offered to the worker; sent or left to the loop, in order


def _response(stream: Any) -> tuple[int, bytes]:
    """One HTTP/1.1 response read off ``stream``: its status and its content-length body."""
    status = int(stream.readline().split()[1])
    length = 0
    while (line := stream.readline()) not in (b"\r\n", b""):
        name, _, value = line.decode("latin-1").partition(":")
        if name.lower() == "content-length":
            length = int(value)
    return status, stream.read(length)
