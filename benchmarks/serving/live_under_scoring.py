"""A live robot's latency alone and while a ``/score`` job runs on the same server, side by side.

One ``geco-serve`` subprocess (``--threads 1``, every other setting its default) serves the
bundled model. The robot is the stock openpi client (``WebsocketClientPolicy``), lock-step,
one call every ``--period-ms`` (0: back to back), all through the run. Rounds alternate two
phases of ``--phase-s`` seconds: the robot alone, then the robot while a scorer thread posts
JSON-lines bodies to
``/score`` one after another (``score_floor.Items``, the same items as ``score_floor.py``); the
scoring phase starts once the server's metrics show batch work queued or computing, and ends
by closing the scorer's connection mid-stream (the server drops the job's items not yet
computing). Reported: the robot's p50/p99 in each phase (calls wholly inside it) and their
ratios, the batch items the server answered per second while the robot ran
(``geco_batch_items_total``), and its rows per step by class (``geco_batch_size_by_class``).

    python -m benchmarks.serving.live_under_scoring [--phase-s 8] [--rounds 3]
        [--period-ms 20] [--tree NAME=PATH] [--quick]
        [--out benchmarks/serving/results/live_under_scoring.json]

``--tree NAME=PATH`` adds a server of another checkout (say the commit before this design),
taking turns with this one round by round, each with its own robot alone and beside scoring.
"""

from __future__ import annotations

import argparse
import http.client
import json
import re
import tempfile
import threading
import time
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.serving.common import LatencySummary, ratio, summarize
from benchmarks.serving.models import observation, served_policy, state_repository
from benchmarks.serving.score_floor import RESULTS, Items
from benchmarks.serving.servers import Launcher, Started

#: Bounds of the waits on the server's metrics (seconds) and their poll interval.
WAIT_S = 60.0
POLL_S = 0.02
SAMPLE = re.compile(r"^(geco_[a-z_]+)\{([^}]*)\} ([0-9.e+-]+|NaN)$")


def metrics(port: int) -> dict[tuple[str, frozenset[tuple[str, str]]], float]:
    """The server's ``geco_*`` samples, by (name, labels)."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as response:
        text = response.read().decode()
    out = {}
    for line in text.splitlines():
        match = SAMPLE.match(line)
        if match:
            labels = frozenset(
                tuple(part.split("=", 1)) for part in re.findall(r'[a-z_]+="[^"]*"', match[2])
            )
            labels = frozenset((k, v.strip('"')) for k, v in labels)
            out[(match[1], labels)] = float(match[3])
    return out


def class_sample(samples: dict[Any, float], name: str, work: str) -> float:
    return sum(v for (n, labels), v in samples.items() if n == name and ("class", work) in labels)


def wait_for(predicate: Any, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"waited {WAIT_S:.0f} s for {what}")
        time.sleep(POLL_S)


class Scorer:
    """Posts the body to ``/score`` again and again until stopped; counts the lines it gets."""

    def __init__(self, port: int, model: str, body: bytes) -> None:
        self.port, self.model, self.body = port, model, body
        self.lines = 0
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._conn: http.client.HTTPConnection | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        seed = 0
        while not self._stop.is_set():
            conn = self._conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=600)
            try:
                conn.request(
                    "POST",
                    f"/v1/models/{self.model}/score?seed={seed}",
                    body=self.body,
                    headers={"content-type": "application/x-ndjson"},
                )
                response = conn.getresponse()
                while not self._stop.is_set():
                    piece = response.read1(1 << 16)
                    if not piece:
                        break
                    self.lines += piece.count(b"\n")
            except (OSError, http.client.HTTPException) as exc:
                if not self._stop.is_set():
                    self.errors.append(f"{type(exc).__name__}: {exc}"[:200])
                    return
            finally:
                conn.close()
            seed += 1

    def stop(self) -> None:
        """Stop, closing the connection mid-stream."""
        self._stop.set()
        if self._conn is not None and self._conn.sock is not None:
            self._conn.sock.close()
        self._thread.join(30)


class Robot:
    """The robot: lock-step calls, one starting every ``period_s``, until stopped; each call's
    start time and latency (ms) recorded."""

    def __init__(self, port: int, obs: dict[str, Any], period_s: float) -> None:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.ws = WebsocketClientPolicy(host="127.0.0.1", port=port)
        self.obs, self.period_s = obs, period_s
        self.calls: list[tuple[float, float]] = []  # (start, latency ms)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        for i in range(20):  # warm-up, not recorded
            self.ws.infer({**self.obs, "seed": 10**6 + i})
        self._thread.start()

    def _run(self) -> None:
        next_start = time.perf_counter()
        seed = 0
        while not self._stop.is_set():
            now = time.perf_counter()
            if now < next_start:
                time.sleep(next_start - now)
            started = time.perf_counter()
            self.ws.infer({**self.obs, "seed": seed})
            self.calls.append((started, (time.perf_counter() - started) * 1e3))
            next_start = started + self.period_s
            seed += 1

    def between(self, start: float, end: float) -> list[float]:
        return [ms for t, ms in self.calls if start <= t and t + ms / 1e3 <= end]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(30)
        self.ws._ws.close()


@dataclass(frozen=True)
class LiveFigures:
    """One server: the robot's latency alone and beside scoring, their p50 and p99 ratios,
    batch items answered per second beside the robot, and by class (``live``, ``batch``) the
    mean rows per step (``None``: no step) and the steps."""

    robot_alone: LatencySummary
    robot_while_scoring: LatencySummary
    p50_ratio: float
    p99_ratio: float
    scoring_frames_per_s_while_live: float
    rows_per_step_while_scoring: dict[str, float | None]
    steps_while_scoring: dict[str, int]

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["robot_alone"] = self.robot_alone.to_json()
        out["robot_while_scoring"] = self.robot_while_scoring.to_json()
        return out


@dataclass(frozen=True)
class LiveUnderScoring:
    """What ``--out`` holds: this checkout's figures (at the top level), each ``--tree``'s
    (``None``: no tree, left out of the JSON) and the run's settings."""

    this: LiveFigures
    trees: dict[str, LiveFigures] | None
    phase_s: float
    rounds: int
    period_ms: float
    items_per_body: int
    threads: int
    server_flags: list[str]
    note: str

    def to_json(self) -> dict[str, Any]:
        out = self.this.to_json()
        if self.trees is not None:
            out["trees"] = {name: figures.to_json() for name, figures in self.trees.items()}
        settings = asdict(self)
        return out | {k: v for k, v in settings.items() if k not in ("this", "trees")}


class Totals:
    """One server's figures over the rounds."""

    def __init__(self) -> None:
        self.alone: list[float] = []
        self.scoring: list[float] = []
        self.frames, self.seconds = 0.0, 0.0
        self.rows: dict[str, list[float]] = {"live": [0.0, 0.0], "batch": [0.0, 0.0]}

    def report(self) -> LiveFigures:
        a, s = summarize(self.alone), summarize(self.scoring)
        return LiveFigures(
            robot_alone=a,
            robot_while_scoring=s,
            p50_ratio=ratio(s.p50_ms, a.p50_ms),
            p99_ratio=ratio(s.p99_ms, a.p99_ms),
            scoring_frames_per_s_while_live=round(self.frames / self.seconds, 1),
            rows_per_step_while_scoring={
                work: round(total / count, 2) if count else None
                for work, (total, count) in self.rows.items()
            },
            steps_while_scoring={work: int(n) for work, (_, n) in self.rows.items()},
        )


def one_round(
    started: Started, model: str, obs: dict[str, Any], body: bytes, args: Any, totals: Totals
) -> None:
    """The robot alone, then beside a scoring job; the figures added to ``totals``. A server
    without per-class metrics (an older checkout) counts the lines its scorer received."""
    port = started.http_port
    robot = Robot(port, obs, args.period_ms / 1e3)
    robot.start()
    try:
        t0 = time.perf_counter()
        time.sleep(args.phase_s)
        alone = robot.between(t0, time.perf_counter())
        before = metrics(port)
        classes = any(key[0] == "geco_batch_size_by_class_count" for key in before)
        scorer = Scorer(port, model, body)
        scorer.start()

        def scoring_started() -> bool:
            if not classes:
                return scorer.lines > 0
            steps = class_sample(metrics(port), "geco_batch_size_by_class_count", "batch")
            return steps > class_sample(before, "geco_batch_size_by_class_count", "batch")

        wait_for(scoring_started, "the scoring job to start computing")
        mid, lines, t1 = metrics(port), scorer.lines, time.perf_counter()
        time.sleep(args.phase_s)
        after, t2 = metrics(port), time.perf_counter()
        scoring = robot.between(t1, t2)
        totals.seconds += t2 - t1
        if classes:
            totals.frames += sum(
                v - mid.get(key, 0.0)
                for key, v in after.items()
                if key[0] == "geco_batch_items_total"
            )
        else:
            totals.frames += scorer.lines - lines
        for work in totals.rows if classes else ():
            for i, suffix in enumerate(("_sum", "_count")):
                name = "geco_batch_size_by_class" + suffix
                totals.rows[work][i] += class_sample(after, name, work) - class_sample(
                    mid, name, work
                )
        scorer.stop()
        if scorer.errors:
            raise RuntimeError(f"the scorer failed: {scorer.errors}")
        if classes:

            def drained() -> bool:
                return class_sample(metrics(port), "geco_queue_depth_by_class", "batch") == 0

            wait_for(drained, "the cancelled job's items to leave the queue")
        else:
            wait_for(lambda: _depth(metrics(port)) == 0, "the cancelled job to leave the queue")
    finally:
        robot.stop()
    totals.alone += alone
    totals.scoring += scoring
    print(
        f"  alone {len(alone)} calls p50 {np.percentile(alone, 50):.2f} ms; with scoring "
        f"{len(scoring)} calls p50 {np.percentile(scoring, 50):.2f} ms",
        flush=True,
    )


def _depth(samples: dict[Any, float]) -> float:
    return sum(v for (name, _), v in samples.items() if name == "geco_queue_depth")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--phase-s", type=float, default=8.0, help="seconds per phase per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--period-ms", type=float, default=20.0, help="0: back to back")
    parser.add_argument("--items", type=int, default=8192, help="items per scoring body")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="40 calls, 1 round (smoke)")
    parser.add_argument("--out", type=Path, default=RESULTS / "live_under_scoring.json")
    parser.add_argument("--server-flag", action="append", default=[], help="more geco-serve flags")
    parser.add_argument(
        "--tree", action="append", default=[], help="NAME=PATH: a server of another checkout too"
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.phase_s, args.rounds, args.items = 2.0, 1, 2048
    trees = dict(t.split("=", 1) for t in args.tree)
    with tempfile.TemporaryDirectory() as tmp:
        repo = state_repository(Path(tmp))
        model, policy = served_policy(repo, "cpu")
        obs = observation(policy)
        body = Items.of(policy, args.items).json_lines()
        with Launcher(Path(tmp), args.threads, "cpu") as launcher:
            launcher.geco("live", repo, extra=args.server_flag)
            for name, path in trees.items():
                tree = Path(path).resolve()
                launcher.geco(f"live@{name}", state_repository(Path(tmp), tree), tree=tree)
            servers = dict(zip(["this", *trees], launcher.wait(), strict=True))
            totals = {name: Totals() for name in servers}
            for r in range(args.rounds):
                for name, started in servers.items():  # the servers take turns
                    print(f"  round {r + 1}, {name}:", end="", flush=True)
                    one_round(started, model, obs, body, args, totals[name])
    result = LiveUnderScoring(
        this=totals["this"].report(),
        trees={name: totals[name].report() for name in trees} if trees else None,
        phase_s=args.phase_s,
        rounds=args.rounds,
        period_ms=args.period_ms,
        items_per_body=args.items,
        threads=args.threads,
        server_flags=args.server_flag,
        note="shared 2-core machine: read the ratios",
    ).to_json()
    print(json.dumps(result, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
