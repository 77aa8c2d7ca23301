"""Every typed error for its cause, on every transport, against the real server."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
from integration.support import ServerProcess, free_port, observation

import geco_client
from geco_client import errors

from .support import API_KEY, LONG_STEPS, urls

TRANSPORTS = ("ws", "http", "grpc")


def long_request(**extra: Any) -> dict[str, Any]:
    return {**observation(0), "max_steps": LONG_STEPS, "tolerance": 0.0, "seed": 1, **extra}


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_invalid_request_names_the_key(shared_server: ServerProcess, transport: str) -> None:
    with geco_client.connect(urls(shared_server, "toy")[transport], API_KEY) as policy:
        with pytest.raises(errors.InvalidRequest, match="observation/sate"):
            policy.infer({**observation(0), "observation/sate": np.zeros(2, np.float32)})
        with pytest.raises(errors.InvalidRequest, match="max_steps"):
            policy.infer({**observation(0), "max_steps": 10**6})
        assert policy.infer(observation(0))["model"] == "toy"  # the connection goes on


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_unauthenticated(shared_server: ServerProcess, transport: str) -> None:
    url = urls(shared_server)[transport]
    with pytest.raises(errors.Unauthenticated, match="missing API key"):
        geco_client.connect(url, connect_timeout=5)
    with pytest.raises(errors.Unauthenticated, match="not valid"):
        geco_client.connect(url, "wrong-key", connect_timeout=5)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_model_not_found(shared_server: ServerProcess, transport: str) -> None:
    with pytest.raises(errors.ModelNotFound, match="nope"):
        geco_client.connect(urls(shared_server, "nope")[transport], API_KEY, connect_timeout=5)


def test_server_unavailable_after_the_retry_window() -> None:
    port = free_port()  # nobody listens there
    for url in (f"ws://127.0.0.1:{port}", f"http://127.0.0.1:{port}", f"grpc://127.0.0.1:{port}"):
        started = time.monotonic()
        with pytest.raises(errors.ServerUnavailable, match=r"not reachable within 0\.5 s"):
            geco_client.connect(url, connect_timeout=0.5)
        assert time.monotonic() - started < 5


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_late_reply_never_answers_the_next_call(
    shared_server: ServerProcess, transport: str
) -> None:
    """A call that times out while the server computes (NFE = LONG_STEPS): the next call gets
    the answer to its own observation, never the late one."""
    url = urls(shared_server, "toy")[transport]
    with geco_client.connect(url, API_KEY, timeout=10) as reference:
        expected = reference.infer({**observation(2), "seed": 5})
    with geco_client.connect(url, API_KEY, timeout=0.15) as policy:
        started = time.monotonic()
        with pytest.raises(errors.RequestTimeout) as caught:
            policy.infer(long_request())
        assert time.monotonic() - started < 2.0
        assert isinstance(caught.value, TimeoutError) and caught.value.code == "DEADLINE_EXCEEDED"
        policy.timeout = 10.0
        reply = policy.infer({**observation(2), "seed": 5})
    assert reply["nfe"] == expected["nfe"] < LONG_STEPS
    np.testing.assert_array_equal(reply["actions"], expected["actions"])


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_overloaded_with_the_retry_hint(shared_server: ServerProcess, transport: str) -> None:
    """One request computing, one queued (the queue holds one): a third is refused at once."""
    url = urls(shared_server, "toy")[transport]
    busy = [geco_client.connect(url, API_KEY, timeout=20) for _ in range(2)]
    threads = [threading.Thread(target=p.infer, args=(long_request(),)) for p in busy]
    try:
        with geco_client.connect(url, API_KEY, timeout=20) as policy:
            before = shared_server.wait_idle("toy")
            threads[0].start()
            shared_server.wait_computing(before, "toy")
            threads[1].start()
            shared_server.wait_queued(1, "toy")
            with pytest.raises(errors.Overloaded, match="queued") as caught:
                policy.infer(observation(0))
        if transport == "ws":  # openpi's text error frame has no room for it
            assert caught.value.retry_after_s is None
        else:
            assert caught.value.retry_after_s is not None and caught.value.retry_after_s >= 1
    finally:
        for thread in threads:
            thread.join(timeout=30)
        for policy in busy:
            policy.close()
