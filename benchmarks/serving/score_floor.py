"""``/score`` throughput against the in-process compute floor, on JSON lines and on parquet.

The floor is ``GeCOPolicy.infer`` in this process, ``--batch`` items a call (256), at the
server's torch thread count; the server is a real ``geco-serve`` subprocess (``--threads``
the same, its own ``--score-batch-size`` unless ``--server-flag`` gives one) scoring the
same items with the same seeds (item i: seed + i) over HTTP, its reply read as it streams.
The variants take turns, round after round (the order rotating), so a slow minute on a
shared machine hits each alike; read the ratios. Each round also checks that the server's
NFE per item equals the floor's.

    python -m benchmarks.serving.score_floor [--items 4096] [--rounds 3] [--threads 1]
        [--tree NAME=PATH] [--quick] [--out benchmarks/serving/results/score_floor.json]

Also reported: the CPU seconds per frame of the floor's process and of each server's (all its
threads), a measure the machine's other load moves less than the wall clock. ``--tree``
adds a server of another checkout (with ``--max-batch-size`` the floor's batch), taking turns.
"""

from __future__ import annotations

import argparse
import http.client
import io
import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.serving.common import ROOT, process_cpu_clock, ratio, this_process_cpu
from benchmarks.serving.models import state_repository
from benchmarks.serving.servers import Launcher, Started
from geco.policy import GeCOPolicy, PolicyRequest

RESULTS = ROOT / "benchmarks" / "serving" / "results"
STATE_KEY = "observation/state"
SEED = 1000
#: Seconds one scoring request may take before the benchmark gives up on it.
REQUEST_TIMEOUT_S = 600.0


@dataclass(frozen=True)
class Items:
    """Observations of the bundled model: its state statistics' mean plus seeded noise (a
    third of a standard deviation), and its prompts in turn."""

    states: np.ndarray  # [N, 39] float32
    prompts: list[str]

    @classmethod
    def of(cls, policy: GeCOPolicy, n: int, seed: int = 0) -> Items:
        stats = policy.cfg.normalization.state[STATE_KEY]
        mean, std = np.asarray(stats.mean), np.asarray(stats.std)
        rng = np.random.default_rng(seed)
        states = (mean + std * rng.standard_normal((n, mean.size)) / 3).astype(np.float32)
        prompts = list(policy.cfg.observation.prompts)
        return cls(states, [prompts[i % len(prompts)] for i in range(n)])

    def __len__(self) -> int:
        return len(self.prompts)

    def observations(self) -> list[dict[str, Any]]:
        return [{STATE_KEY: s, "prompt": p} for s, p in zip(self.states, self.prompts, strict=True)]

    def json_lines(self) -> bytes:
        return b"".join(
            json.dumps({STATE_KEY: s.tolist(), "prompt": p}).encode() + b"\n"
            for s, p in zip(self.states, self.prompts, strict=True)
        )

    def parquet(self) -> bytes:
        """A LeRobot-style data file: ``observation.state``, ``task``, episode and frame."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        n, width = self.states.shape
        state = pa.FixedSizeListArray.from_arrays(pa.array(self.states.reshape(-1)), width)
        table = pa.table(
            {
                "observation.state": state,
                "task": pa.array(self.prompts),
                "episode_index": pa.array(np.arange(n) // 200, type=pa.int64()),
                "frame_index": pa.array(np.arange(n) % 200, type=pa.int64()),
            }
        )
        out = io.BytesIO()
        pq.write_table(table, out)
        return out.getvalue()


@dataclass(frozen=True)
class FloorFigures:
    """By variant (``floor``, then ``body`` or ``body@tree``): frames per second over the
    median round, each round's seconds, the ratio to the floor's rate, the floor's CPU over the
    server's, CPU µs per frame, the least share of items with the floor's NFE, body bytes."""

    frames_per_s: dict[str, float]
    seconds: dict[str, list[float]]
    ratio_to_floor: dict[str, float]
    cpu_ratio_floor_to_server: dict[str, float]
    cpu_us_per_frame: dict[str, float]
    same_nfe_as_floor: dict[str, float]
    bytes: dict[str, int]


@dataclass(frozen=True)
class ScoreFloor:
    """What ``--out`` holds: the figures and the run's settings."""

    figures: FloorFigures
    items: int
    rounds: int
    threads: int
    batch: int
    server_flags: list[str]
    note: str

    def to_json(self) -> dict[str, Any]:
        settings = {k: v for k, v in asdict(self).items() if k != "figures"}
        return asdict(self.figures) | settings


BODIES = {
    "jsonl": ("application/x-ndjson", Items.json_lines),
    "parquet": ("application/vnd.apache.parquet", Items.parquet),
}


def floor(
    policy: GeCOPolicy, items: Items, batch: int, seed: int = SEED
) -> tuple[float, list[int]]:
    """Seconds to score every item in process, ``batch`` a call, and each item's NFE."""
    observations = items.observations()
    nfe: list[int] = []
    started = time.perf_counter()
    for first in range(0, len(observations), batch):
        requests = [
            PolicyRequest(obs, seed=seed + first + i)
            for i, obs in enumerate(observations[first : first + batch])
        ]
        nfe += [out.nfe for out in policy.infer(requests)]
    return time.perf_counter() - started, nfe


def score(
    port: int, model: str, body: bytes, content_type: str, seed: int = SEED
) -> tuple[float, list[dict[str, Any]], dict[str, Any]]:
    """Seconds from sending the body to the summary line, every item's line, the summary."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=REQUEST_TIMEOUT_S)
    try:
        started = time.perf_counter()
        conn.request(
            "POST",
            f"/v1/models/{model}/score?seed={seed}",
            body=body,
            headers={"content-type": content_type},
        )
        response = conn.getresponse()
        text = response.read()
        seconds = time.perf_counter() - started
    finally:
        conn.close()
    if response.status != 200:
        raise RuntimeError(f"/score answered {response.status}: {text[:300]!r}")
    lines = [json.loads(line) for line in text.splitlines() if line.strip()]
    return seconds, lines[:-1], lines[-1]["summary"]


def measure(
    servers: dict[str, Started],
    model: str,
    policy: GeCOPolicy,
    items: Items,
    rounds: int,
    batch: int,
    only: tuple[str, ...] = tuple(BODIES),
) -> FloorFigures:
    """``servers``: by name, ``this`` first; the others' variants are named ``body@name``."""
    made = {name: (kind, make(items)) for name, (kind, make) in BODIES.items() if name in only}
    bodies = {
        (body if server == "this" else f"{body}@{server}"): (kind, data, started)
        for server, started in servers.items()
        for body, (kind, data) in made.items()
    }
    names = ["floor", *bodies]
    seconds: dict[str, list[float]] = {name: [] for name in names}
    cpu: dict[str, list[float]] = {name: [] for name in names}  # CPU seconds of the scorer
    same_nfe: dict[str, list[float]] = {name: [] for name in bodies}
    # One untimed pass each: the server's first request and the floor's first batch.
    floor_nfe = floor(policy, items, batch)[1]
    for kind, body, started in bodies.values():
        score(started.http_port, model, body, kind)
    for r in range(rounds):
        order = names[r % len(names) :] + names[: r % len(names)]
        for name in order:
            if name == "floor":
                clock = this_process_cpu
            else:
                kind, body, started = bodies[name]
                clock = process_cpu_clock(started.pid)
            before = clock()
            if name == "floor":
                s, floor_nfe = floor(policy, items, batch)
            else:
                s, lines, summary = score(started.http_port, model, body, kind)
                assert summary["count"] == len(items) and summary["errors"] == 0, summary
                nfe = [line["nfe"] for line in lines]
                same_nfe[name].append(float(np.mean(np.equal(nfe, floor_nfe))))
            seconds[name].append(s)
            cpu[name].append(clock() - before)
            print(
                f"  round {r + 1} {name:8s} {len(items) / s:8.0f} frames/s, "
                f"{1e6 * cpu[name][-1] / len(items):7.0f} CPU µs/frame",
                flush=True,
            )
    rates = {name: len(items) / float(np.median(s)) for name, s in seconds.items()}
    return FloorFigures(
        frames_per_s={k: round(v, 1) for k, v in rates.items()},
        seconds={k: [round(x, 3) for x in v] for k, v in seconds.items()},
        ratio_to_floor={name: ratio(rates[name], rates["floor"]) for name in bodies},
        cpu_ratio_floor_to_server={
            name: ratio(float(np.median(cpu["floor"])), float(np.median(cpu[name])))
            for name in bodies
        },
        cpu_us_per_frame={
            k: round(1e6 * float(np.median(v)) / len(items), 1) for k, v in cpu.items()
        },
        same_nfe_as_floor={k: min(v) for k, v in same_nfe.items()},
        bytes={name: len(data) for name, (_, data) in made.items()},
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--items", type=int, default=4096)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads, both sides")
    parser.add_argument("--batch", type=int, default=256, help="the floor's items a call")
    parser.add_argument("--bodies", default=",".join(BODIES), help="which: jsonl,parquet")
    parser.add_argument("--quick", action="store_true", help="256 items, 1 round (smoke)")
    parser.add_argument("--out", type=Path, default=RESULTS / "score_floor.json")
    parser.add_argument("--server-flag", action="append", default=[], help="more geco-serve flags")
    parser.add_argument(
        "--tree",
        action="append",
        default=[],
        help="NAME=PATH: a server of another checkout too (with --max-batch-size BATCH)",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.items, args.rounds = 256, 1
    import torch

    from benchmarks.serving.models import served_policy
    from geco_server.runtime.allocator import keep_large_buffers

    keep_large_buffers()  # the servers' malloc thresholds: a fair floor
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp, torch.inference_mode():
        repo = state_repository(Path(tmp))
        model, policy = served_policy(repo, "cpu")
        items = Items.of(policy, args.items)
        trees = dict(t.split("=", 1) for t in args.tree)
        with Launcher(Path(tmp), args.threads, "cpu") as launcher:
            launcher.geco("score", repo, extra=args.server_flag)
            for name, path in trees.items():  # an older checkout: its best batch setting
                tree = Path(path).resolve()
                launcher.geco(
                    f"score@{name}",
                    state_repository(Path(tmp), tree),
                    tree=tree,
                    extra=["--max-batch-size", str(args.batch)],
                )
            servers = dict(zip(["this", *trees], launcher.wait(), strict=True))
            only = tuple(args.bodies.split(","))
            figures = measure(servers, model, policy, items, args.rounds, args.batch, only)
    result = ScoreFloor(
        figures=figures,
        items=args.items,
        rounds=args.rounds,
        threads=args.threads,
        batch=args.batch,
        server_flags=args.server_flag,
        note="shared 2-core machine: read the ratios",
    ).to_json()
    print(json.dumps(result, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
