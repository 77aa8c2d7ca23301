"""What the integration tests share: a server subprocess handle and factory, request builders.

See ``conftest.py`` for the fixtures built on these.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from server_harness import (  # noqa: F401  (re-exported: the integration tests import them here)
    BASE_FLAGS,
    LONG_STEPS,
    READY_TIMEOUT_S,
    STOP_TIMEOUT_S,
    AnsweredFirst,
    ServerFactory,
    ServerProcess,
    ServerStartError,
    free_port,
    free_ports,
    merge_flags,
    server_env,
)

from geco.toy import PROMPT_KEY, STATE_KEY, label_state

ROOT = Path(__file__).resolve().parents[2]
MODEL = "toy"
NUM_LABELS = 3
HORIZON, ACTION_DIM = 4, 2
#: A server started with this ``--max-steps-limit`` accepts the "long" requests below.
LONG_STEPS_LIMIT = LONG_STEPS


def observation(label: int = 0, *, as_list: bool = False, **extra: Any) -> dict[str, Any]:
    """A toy observation (state of ``label``, its prompt), plus any request parameters."""
    state = label_state(label % NUM_LABELS, NUM_LABELS)
    obs: dict[str, Any] = {
        STATE_KEY: state.tolist() if as_list else state,
        PROMPT_KEY: f"go to target {label % NUM_LABELS}",
    }
    obs.update(extra)
    return obs


def json_observation(label: int = 0, **extra: Any) -> dict[str, Any]:
    return observation(label, as_list=True, **extra)


def long_request(**extra: Any) -> dict[str, Any]:
    """A JSON request that keeps the worker busy for ``LONG_STEPS`` steps (needs
    ``LONG_STEPS_LIMIT``); see ``server_harness.LONG_STEPS`` for how long that is."""
    return json_observation(0, max_steps=LONG_STEPS, tolerance=0.0, seed=1, **extra)


# --- small helpers the tests share --------------------------------------------------------


def assert_actions(actions: Any) -> np.ndarray:
    array = np.asarray(actions, dtype=np.float32)
    assert array.shape == (HORIZON, ACTION_DIM)
    assert np.isfinite(array).all()
    return array


def error_of(response: httpx.Response) -> dict[str, Any]:
    """The ``{"code", "message", "key"?}`` error of a JSON error response."""
    assert response.headers["content-type"].startswith("application/json"), response.headers
    body = response.json()
    assert set(body) == {"error"}, body
    assert "Traceback" not in response.text
    return body["error"]


@contextlib.contextmanager
def openpi_policy(server: ServerProcess, api_key: str | None = None) -> Iterator[Any]:
    """A stock openpi ``WebsocketClientPolicy`` on ``server``, closed afterwards."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    policy = WebsocketClientPolicy("127.0.0.1", server.port, api_key=api_key)
    try:
        yield policy
    finally:
        policy._ws.close()
