"""Served latency of warm against cold planning calls, through the server, stock openpi client.

One ``geco-serve`` on the bundled ``models/`` (``geco-metaworld-mt10``); Meta-World MT10
episodes in MuJoCo, each driven by ``ActionChunkBroker`` over openpi's own
``WebsocketClientPolicy``: cold (every call from noise) and warm (``warm_start=True``: each
replanning call sends the unexecuted rest of the chunk as ``prev_actions``). Modes alternate
episode by episode on the same layouts, so the machine's noise hits both alike. Reported per
mode: the round trip of every planning call (p50/p99), mean NFE, success, warm share.

    .venv/bin/python -m benchmarks.serving.warm_latency [--episodes 3] [--tasks mt10]

Writes ``results/warm_latency.json`` and ``results/warm_latency.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from benchmarks.serving.common import ROOT, LatencySummary, summarize
from benchmarks.serving.servers import Launcher
from geco_client import ActionChunkBroker, BasePolicy
from geco_client.sim.envs import EVAL_SEED_BASE, MT10, TaskEnv, observation

RESULTS = Path(__file__).resolve().parent / "results"


@dataclass(frozen=True)
class Call:
    """One planning call: its round trip (ms), the server's NFE, whether it was warm-started."""

    ms: float
    nfe: int
    warm: bool


@dataclass(frozen=True)
class ModeResult:
    """One mode's calls: their round trips, mean NFE, warm share, and the episodes' success."""

    latency: LatencySummary
    mean_nfe: float
    warm_share: float
    success: float

    def to_json(self) -> dict[str, Any]:
        return self.latency.to_json() | {
            "mean_nfe": self.mean_nfe,
            "warm_share": self.warm_share,
            "success": self.success,
        }


@dataclass(frozen=True)
class WarmLatencyReport:
    """What ``warm_latency.json`` holds (``to_json``); reductions are warm against cold."""

    command: str
    tasks: list[str]
    episodes_per_task: int
    wall_s: float
    modes: dict[str, ModeResult]
    p50_reduction: float
    p99_reduction: float

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["modes"] = {mode: m.to_json() for mode, m in self.modes.items()}
        return out


class TimedOpenpi(BasePolicy):
    """The stock openpi client as a ``BasePolicy``, with every call's round trip recorded."""

    def __init__(self, client: WebsocketClientPolicy) -> None:
        self.client = client
        self.calls: list[Call] = []

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        started = time.perf_counter()
        reply = dict(self.client.infer(obs))
        self.calls.append(
            Call(
                ms=(time.perf_counter() - started) * 1e3,
                nfe=int(reply["nfe"]),
                warm=bool(reply.get("warm_started", False)),
            )
        )
        return reply

    def get_server_metadata(self) -> dict[str, Any]:
        return dict(self.client.get_server_metadata())


def episode(broker: ActionChunkBroker, env: TaskEnv, seed: int, steps: int) -> bool:
    broker.reset()
    state = env.reset(seed)
    for t in range(steps):
        reply = broker.infer({**observation(state, env.task), "seed": seed * 1024 + t})
        state, success = env.step(reply["actions"])
        if success:
            return True
    return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=3, help="per task and mode")
    parser.add_argument("--tasks", default="mt10", help="mt10 or a comma list")
    parser.add_argument("--episode-steps", type=int, default=200)
    parser.add_argument(
        "--models", type=Path, default=ROOT / "models", help="model repository to serve"
    )
    args = parser.parse_args(argv)
    tasks = list(MT10) if args.tasks == "mt10" else args.tasks.split(",")
    modes = {"cold": False, "warm": True}
    calls: dict[str, list[Call]] = {m: [] for m in modes}
    successes: dict[str, list[bool]] = {m: [] for m in modes}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as logs, Launcher(Path(logs), 1, "cpu") as launcher:
        launcher.geco("geco", args.models)
        (server,) = launcher.wait()
        client = WebsocketClientPolicy(host="127.0.0.1", port=server.http_port)
        timed = TimedOpenpi(client)
        for task in tasks:
            env = TaskEnv(task)
            try:
                for index in range(args.episodes):
                    seed = EVAL_SEED_BASE + index
                    for mode, warm_start in modes.items():  # alternating, same layout
                        broker = ActionChunkBroker(timed, warm_start=warm_start)
                        before = len(timed.calls)
                        ok = episode(broker, env, seed, args.episode_steps)
                        calls[mode].extend(timed.calls[before:])
                        successes[mode].append(ok)
            finally:
                env.close()
    wall_s = round(time.perf_counter() - started, 1)
    results = {
        mode: ModeResult(
            latency=summarize([c.ms for c in calls[mode]]),
            mean_nfe=float(np.mean([c.nfe for c in calls[mode]])),
            warm_share=float(np.mean([c.warm for c in calls[mode]])),
            success=float(np.mean(successes[mode])),
        )
        for mode in modes
    }
    cold, warm = results["cold"], results["warm"]
    report = WarmLatencyReport(
        command=" ".join([Path(sys.argv[0]).name, *(argv or sys.argv[1:])]),
        tasks=tasks,
        episodes_per_task=args.episodes,
        wall_s=wall_s,
        modes=results,
        p50_reduction=round(1 - warm.latency.p50_ms / cold.latency.p50_ms, 3),
        p99_reduction=round(1 - warm.latency.p99_ms / cold.latency.p99_ms, 3),
    )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "warm_latency.json").write_text(json.dumps(report.to_json(), indent=1) + "\n")
    lines = markdown(report)
    (RESULTS / "warm_latency.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def markdown(report: WarmLatencyReport) -> list[str]:
    lines = [
        "# Served latency, warm against cold (stock openpi client, bundled model)",
        "",
        f"`{report.command}`: {len(report.tasks)} tasks × {report.episodes_per_task} episodes "
        f"per mode, modes alternating on the same layouts; {report.wall_s} s.",
        "",
        "| mode | calls | p50 ms | p99 ms | mean ms | mean NFE | warm share | success |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for mode, m in report.modes.items():
        lines.append(
            f"| {mode} | {m.latency.n} | {m.latency.p50_ms:.2f} | {m.latency.p99_ms:.2f} "
            f"| {m.latency.mean_ms:.2f} "
            f"| {m.mean_nfe:.2f} | {m.warm_share:.2f} | {m.success:.3f} |"
        )
    lines += [
        "",
        f"p50 down {report.p50_reduction:.0%}, p99 down {report.p99_reduction:.0%} "
        "(warm against cold).",
    ]
    return lines


if __name__ == "__main__":
    sys.exit(main())
