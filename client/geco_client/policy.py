"""The policy interface every piece of the client implements (openpi's shape).

A robot loop holds one ``BasePolicy``: the remote policy returned by ``connect``, or a wrapper
around one (``ActionChunkBroker``, ``OODWatchdog``), so behaviour is added by wrapping.
"""

from __future__ import annotations

import abc
from typing import Any

__all__ = ["BasePolicy"]


class BasePolicy(abc.ABC):
    """``infer(obs) -> dict`` once per planning (or control) step; ``reset()`` between episodes.

    ``obs`` maps the keys the model declares (``observation/state``, ``prompt``, …) to numpy
    arrays and strings, plus optional request parameters (``max_steps``, ``tolerance``,
    ``seed``, ``return_trace``). The reply holds numpy arrays and Python scalars.
    """

    @abc.abstractmethod
    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """Plan for ``obs``; raises a ``geco_client.errors.ClientError`` on failure."""

    def reset(self) -> None:  # noqa: B027 - optional hook, no-op by default
        """Forget per-episode state (buffered actions, OOD history); the connection stays."""

    def get_server_metadata(self) -> dict[str, Any]:
        """What the server says about the model: observation and action specs, sampler, OOD."""
        return {}

    def close(self) -> None:  # noqa: B027 - optional hook, no-op by default
        """Release the connection; a closed remote policy reconnects on its next call."""

    def __enter__(self) -> BasePolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
