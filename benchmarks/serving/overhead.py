"""Section 1: one client per transport against the policy called in-process.

Per model, the in-process ``policy.infer`` (the floor: Σ NFE field passes + one encoding +
normalisation) and every transport take turns in blocks on the same observation and seeds; the
added time and the ratio to in-process are reported per transport.
"""

from __future__ import annotations

from typing import Any

from benchmarks.serving import clients
from benchmarks.serving.common import Profile, interleaved, ratio, summarize
from benchmarks.serving.servers import Started
from geco.policy import GeCOPolicy


def measure(
    profile: Profile,
    server: Started,
    model: str,
    policy: GeCOPolicy,
    obs: dict[str, Any],
    requests: int,
) -> dict[str, Any]:
    made = {"in_process": clients.in_process(policy, obs)}
    for name in clients.TRANSPORTS:
        made[name] = clients.transport(name, server.http_port, server.grpc_port, model, obs)
    try:
        calls = {k: c[0] for k, c in made.items()}
        ms = interleaved(calls, requests, profile.block, profile.warmup)
    finally:
        for _, close in made.values():
            close()
    floor = summarize(ms["in_process"])
    out: dict[str, Any] = {"model": model, "requests": requests, "in_process": floor}
    for name in clients.TRANSPORTS:
        s = summarize(ms[name])
        s["ratio_p50"] = ratio(s["p50_ms"], floor["p50_ms"])
        s["ratio_p99"] = ratio(s["p99_ms"], floor["p99_ms"])
        s["added_p50_ms"] = round(s["p50_ms"] - floor["p50_ms"], 3)
        out[name] = s
    return out
