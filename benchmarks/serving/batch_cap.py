"""Does the batch cap hold under concurrent warm calls? ``geco_batch_size`` says.

One ``geco-serve`` per tree (this checkout, and ``--tree NAME=PATH`` for another) on the
bundled model repository with ``--max-batch-size``; ``--robots`` threads each drive a
``geco_client`` HTTP policy through an MT10 observation stream, every call after the first a
warm replan (``prev_actions``: the last reply's actions after ``steps_per_call``), so each
warm call brings its contrast probe row. Then the server's own ``/metrics``: how many compute
steps it made and how many held more rows than the cap.

    python -m benchmarks.serving.batch_cap --tree base=/tmp/base
"""

from __future__ import annotations

import argparse
import re
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np

from benchmarks.serving.common import ROOT
from benchmarks.serving.servers import Launcher
from geco_client import connect

MODEL = "geco-metaworld-mt10"


@dataclass(frozen=True)
class CapReport:
    steps: int
    over_cap: int
    largest_bucket: str
    calls: int


def drive(url: str, robots: int, calls: int) -> int:
    """``robots`` threads, ``calls`` planning calls each, warm after the first; calls made."""
    made = [0] * robots

    def robot(r: int) -> None:
        rng = np.random.default_rng(r)
        with connect(url, timeout=60.0) as policy:
            meta = policy.get_server_metadata()
            spc = meta["action_spec"]["steps_per_call"]
            prompt = meta["prompts"][r % len(meta["prompts"])]
            prev = None
            for c in range(calls):
                state = rng.normal(scale=0.1, size=39).astype(np.float32)
                obs = {"observation/state": state, "prompt": prompt, "seed": r * 10_000 + c}
                if prev is not None:
                    obs["prev_actions"] = prev
                reply = policy.infer(obs)
                prev = np.asarray(reply["actions"][spc:], dtype=np.float32)
                made[r] += 1

    threads = [threading.Thread(target=robot, args=(r,)) for r in range(robots)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(made)


def batch_sizes(http_port: int, cap: int) -> tuple[int, int, str]:
    """(steps, steps over ``cap`` rows, the smallest bucket holding every step)."""
    text = httpx.get(f"http://127.0.0.1:{http_port}/metrics", timeout=10).text
    buckets: dict[float, float] = {}
    for labels, value in re.findall(r"^geco_batch_size_bucket\{([^}]*)\} (\S+)$", text, re.M):
        found = dict(re.findall(r'(\w+)="([^"]*)"', labels))
        if found.get("model") == MODEL:
            buckets[float(found["le"])] = float(value)  # "+Inf" parses as inf
    total = int(buckets[float("inf")])
    within = max((v for le, v in buckets.items() if le <= cap), default=0.0)
    largest = min(le for le, v in buckets.items() if v >= total)
    return total, int(total - within), f"{largest:g}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", action="append", default=[], metavar="NAME=PATH")
    parser.add_argument("--robots", type=int, default=16)
    parser.add_argument("--calls", type=int, default=30, help="per robot")
    parser.add_argument("--max-batch-size", type=int, default=4)
    args = parser.parse_args(argv)
    trees = {"this": ROOT}
    for spec in args.tree:
        name, _, path = spec.partition("=")
        trees[name] = Path(path).resolve()
    reports: dict[str, CapReport] = {}
    with tempfile.TemporaryDirectory() as logs:
        for name, tree in trees.items():
            with Launcher(Path(logs), threads=1, device="cpu") as launcher:
                extra = ["--max-batch-size", str(args.max_batch_size)]
                launcher.geco(name, tree / "models", tree=tree, extra=extra)
                (server,) = launcher.wait()
                url = f"http://127.0.0.1:{server.http_port}/{MODEL}"
                calls = drive(url, args.robots, args.calls)
                steps, over, largest = batch_sizes(server.http_port, args.max_batch_size)
                reports[name] = CapReport(steps, over, largest, calls)
    print(
        f"{args.robots} robots x {args.calls} calls (warm after the first), "
        f"--max-batch-size {args.max_batch_size}, model {MODEL}"
    )
    print("| tree | calls | compute steps | steps over the cap | every step within bucket le |")
    print("|---|---:|---:|---:|---|")
    for name, r in reports.items():
        print(f"| {name} | {r.calls} | {r.steps} | {r.over_cap} | {r.largest_bucket} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
