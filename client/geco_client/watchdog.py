"""``OODWatchdog``: stop an episode at the first out-of-distribution planning call.

The paper's early reporting (§4.3): the field norm at the returned actions, ``ood_score``, is
flagged by the server against the model's calibrated threshold (``ood``). The watchdog follows
that flag, or a threshold of its own on ``ood_score``, over an episode, and records the first
flagged call: its index (0-based, counting this episode's calls) and score.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from geco_client.policy import BasePolicy

__all__ = ["OODStop", "OODWatchdog"]


@dataclass(frozen=True)
class OODStop:
    call: int  # the flagged call's index in the episode
    score: float  # its ood_score
    threshold: float | None  # the client-side threshold, None when the server's flag decided


class OODWatchdog(BasePolicy):
    """Wraps a chunk policy (put it inside an ``ActionChunkBroker`` to watch planning calls).

    Each reply gains ``ood_stop`` (whether the episode should stop); ``stop`` holds the first
    flagged call until ``reset()``. ``score_threshold`` replaces the server's flag."""

    def __init__(self, policy: BasePolicy, score_threshold: float | None = None) -> None:
        self.policy = policy
        self.score_threshold = score_threshold
        self.calls = 0
        self.stop: OODStop | None = None

    @property
    def should_stop(self) -> bool:
        return self.stop is not None

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        reply = self.policy.infer(obs)
        score = float(reply["ood_score"])
        if self.score_threshold is None:
            flagged = bool(reply["ood"])
        else:
            flagged = score > self.score_threshold
        if flagged and self.stop is None:
            self.stop = OODStop(self.calls, score, self.score_threshold)
        self.calls += 1
        reply["ood_stop"] = self.stop is not None
        return reply

    def reset(self) -> None:
        self.calls, self.stop = 0, None
        self.policy.reset()

    def get_server_metadata(self) -> dict[str, Any]:
        return self.policy.get_server_metadata()

    def close(self) -> None:
        self.policy.close()
