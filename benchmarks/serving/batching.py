"""Section 3: throughput and p99 vs concurrent clients, per batching mode.

Three servers of the same model, one per mode — ``none`` (one request at a time), ``batch``
(batch-level: a batch runs to completion before the next starts) and ``iteration`` (requests
join the running optimisation at its next step) — driven by N stock openpi clients each; rounds
alternate between the modes so machine drift hits them alike.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from benchmarks.serving import clients
from benchmarks.serving.common import LoadRound, LoadSummary, Profile, load, merge_rounds
from benchmarks.serving.servers import Started

MODES = ("none", "batch", "iteration")


@dataclass(frozen=True)
class BatchingSection:
    """Section 3: by number of concurrent clients, each mode's merged rounds (``MODES``)."""

    by_clients: dict[int, dict[str, LoadSummary]]

    def to_json(self) -> dict[str, Any]:
        return {
            str(n): {m: s.to_json() for m, s in row.items()} for n, row in self.by_clients.items()
        }


def measure(profile: Profile, servers: dict[str, Started], obs: dict[str, Any]) -> BatchingSection:
    out: dict[int, dict[str, LoadSummary]] = {}
    for n in profile.batching_clients:
        rounds: dict[str, list[LoadRound]] = {m: [] for m in MODES}
        for r in range(profile.rounds):
            order = MODES[r % len(MODES) :] + MODES[: r % len(MODES)]
            for mode in order:
                port = servers[mode].http_port
                rounds[mode].append(
                    load(
                        functools.partial(clients.websocket, port, obs),
                        n,
                        profile.per_client,
                        profile.load_timeout_s,
                    )
                )
        out[n] = {m: merge_rounds(rounds[m]) for m in MODES}
    return BatchingSection(out)
