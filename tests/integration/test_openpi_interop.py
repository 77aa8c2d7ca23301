"""A stock ``openpi_client.WebsocketClientPolicy`` against the real server."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import websockets.exceptions
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from geco.toy import PROMPT_KEY, STATE_KEY

from .support import (
    ACTION_DIM,
    HORIZON,
    MODEL,
    ServerProcess,
    assert_actions,
    observation,
    openpi_policy,
)


@pytest.fixture(scope="module")
def policy(default_server: ServerProcess) -> Iterator[WebsocketClientPolicy]:
    with openpi_policy(default_server) as client:
        yield client


def test_metadata_describes_observation_and_action_specs(policy: WebsocketClientPolicy) -> None:
    meta = policy.get_server_metadata()
    assert meta["model"] == MODEL
    assert meta["objective"] == "geco"
    spec = {f["key"]: f for f in meta["observation_spec"]}
    assert spec[STATE_KEY] == {"key": STATE_KEY, "kind": "state", "dtype": "float32", "shape": [2]}
    assert spec[PROMPT_KEY]["kind"] == "prompt"
    assert meta["action_spec"]["horizon"] == HORIZON
    assert meta["action_spec"]["dim"] == ACTION_DIM
    assert meta["action_spec"]["dtype"] == "float32"
    assert meta["action_horizon"] == HORIZON
    assert "go to target 0" in meta["prompts"]


def test_infer_returns_the_documented_fields(default_server: ServerProcess) -> None:
    # A connection of its own, so the first call is the connection's first.
    with openpi_policy(default_server) as client:
        assert isinstance(client, WebsocketClientPolicy)
        first = client.infer(observation(1))
        second = client.infer(observation(1))
    for response in (first, second):
        actions = response["actions"]
        assert isinstance(actions, np.ndarray)
        assert actions.dtype == np.float32
        assert actions.shape == (HORIZON, ACTION_DIM)
        assert np.isfinite(actions).all()
        assert isinstance(response["nfe"], int) and 1 <= response["nfe"] <= 30
        assert isinstance(response["ood_score"], float) and np.isfinite(response["ood_score"])
        assert isinstance(response["ood"], bool)
        assert isinstance(response["converged"], bool)
        assert response["model"] == MODEL
        assert response["version"] == "1"
        assert response["policy_timing"]["infer_ms"] > 0
        assert response["server_timing"]["infer_ms"] > 0
        assert "residual_norms" not in response
    assert "prev_total_ms" not in first["server_timing"]
    assert second["server_timing"]["prev_total_ms"] > 0
    # The previous round trip in the server covers at least its inference.
    assert second["server_timing"]["prev_total_ms"] >= first["server_timing"]["infer_ms"] * 0.99


def test_return_trace_adds_one_residual_norm_per_field_evaluation(
    policy: WebsocketClientPolicy,
) -> None:
    response = policy.infer(observation(0, return_trace=True))
    norms = response["residual_norms"]
    assert len(norms) == response["nfe"]
    assert all(np.isfinite(n) and n >= 0 for n in norms)
    assert norms[-1] == pytest.approx(response["ood_score"], rel=1e-5)
    capped = policy.infer(observation(0, return_trace=True, max_steps=3, tolerance=0.0))
    assert capped["nfe"] == 3 and len(capped["residual_norms"]) == 3
    assert capped["converged"] is False


def test_same_seed_gives_identical_actions(policy: WebsocketClientPolicy) -> None:
    a = policy.infer(observation(2, seed=1234))
    b = policy.infer(observation(2, seed=1234))
    c = policy.infer(observation(2, seed=1235))
    np.testing.assert_array_equal(a["actions"], b["actions"])
    assert a["nfe"] == b["nfe"]
    assert not np.array_equal(a["actions"], c["actions"])


def test_bad_request_raises_runtime_error_naming_the_key_and_connection_survives(
    policy: WebsocketClientPolicy,
) -> None:
    bad = observation(0)
    del bad[PROMPT_KEY]
    with pytest.raises(RuntimeError, match="'prompt'") as info:
        policy.infer(bad)
    assert "INVALID_ARGUMENT" in str(info.value)
    assert "Traceback" not in str(info.value)
    with pytest.raises(RuntimeError, match="max_steps"):
        policy.infer(observation(0, max_steps=0))
    with pytest.raises(RuntimeError, match="observation/state"):
        policy.infer({**observation(0), STATE_KEY: np.zeros(3, np.float32)})
    good = policy.infer(observation(0))
    assert_actions(good["actions"])


def test_named_model_route_and_unknown_model_handshake(default_server: ServerProcess) -> None:
    policy = WebsocketClientPolicy(f"{default_server.ws_url}/ws/{MODEL}")
    try:
        assert policy.get_server_metadata()["model"] == MODEL
        assert_actions(policy.infer(observation(0))["actions"])
    finally:
        policy._ws.close()
    with pytest.raises(websockets.exceptions.InvalidStatus) as info:
        WebsocketClientPolicy(f"{default_server.ws_url}/ws/nope")
    assert info.value.response.status_code == 404
    assert b"NOT_FOUND" in info.value.response.body


@pytest.mark.parametrize("path", ["/ws/", f"/ws/{MODEL}/more", "/elsewhere"])
def test_other_websocket_paths_are_refused_at_the_handshake(
    default_server: ServerProcess, path: str
) -> None:
    # Only / and /ws/{model} are openpi sessions (the raw route); the rest reach the HTTP app,
    # which has no WebSocket there and refuses before accepting.
    with pytest.raises(websockets.exceptions.InvalidStatus) as info:
        WebsocketClientPolicy(f"{default_server.ws_url}{path}")
    assert info.value.response.status_code == 403
