"""Every transport against the real server: the same reply keys, types and values."""

from __future__ import annotations

import numpy as np
import pytest
from integration.support import ServerProcess, observation

import geco_client

from .support import API_KEY, MT10_MODEL, mt10_observation, urls

TRANSPORTS = ("ws", "http", "grpc")
REPLY_TYPES = {
    "actions": np.ndarray,
    "nfe": int,
    "ood_score": float,
    "ood": bool,
    "converged": bool,
    "warm_started": bool,
    "model": str,
    "version": str,
    "seed": int,
    "queue_ms": float,
    "policy_timing": dict,
    "server_timing": dict,
    "client_timing": dict,
}


def test_every_transport_gives_the_same_reply(shared_server: ServerProcess) -> None:
    replies, metadata = {}, {}
    for name, url in urls(shared_server).items():
        with geco_client.connect(url, API_KEY) as policy:
            metadata[name] = policy.get_server_metadata()
            replies[name] = policy.infer({**mt10_observation(1), "seed": 7})
    for name, reply in replies.items():
        assert {k: type(v) for k, v in reply.items()} == REPLY_TYPES, name
        assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (16, 4)
        assert set(reply["server_timing"]) == {"infer_ms", "queue_ms"}
        assert reply["model"] == MT10_MODEL and reply["seed"] == 7
        np.testing.assert_array_equal(reply["actions"], replies["ws"]["actions"])
        assert reply["nfe"] == replies["ws"]["nfe"]
        assert reply["ood_score"] == pytest.approx(replies["ws"]["ood_score"], rel=1e-6)
        assert metadata[name] == metadata["ws"]
    assert metadata["ws"]["action_spec"]["steps_per_call"] == 8


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_model_by_url_path_or_argument(shared_server: ServerProcess, transport: str) -> None:
    by_path = geco_client.connect(urls(shared_server, "toy")[transport], API_KEY)
    by_argument = geco_client.connect(urls(shared_server)[transport], API_KEY, model="toy")
    with by_path, by_argument:
        assert by_path.get_server_metadata()["model"] == "toy"
        a = by_path.infer({**observation(1), "seed": 3, "return_trace": True})
        b = by_argument.infer({**observation(1), "seed": 3, "return_trace": True})
    assert a["model"] == b["model"] == "toy"
    np.testing.assert_array_equal(a["actions"], b["actions"])
    assert a["residual_norms"].dtype == np.float64 and len(a["residual_norms"]) == a["nfe"]


def test_unsupported_urls_are_refused() -> None:
    with pytest.raises(ValueError, match="scheme"):
        geco_client.connect("ftp://127.0.0.1:8000")
    with pytest.raises(ValueError, match="WebSocket path"):
        geco_client.connect("ws://127.0.0.1:8000/some/where")
