"""Planning-call wall time in process at batch 1: does time follow NFE, and what does a warm
call cost, in this checkout and (``--tree NAME=PATH``) in another one, side by side.

On observations the bundled model met in Meta-World (the first state of MT10 layouts), one
call at a time with one torch thread (as the server's worker runs), the variants take turns
per observation:

- ``cold``: the checkpoint's K_max and τ, stopping early per sample;
- ``forced``: the same call forced to K_max (τ = 0, it never converges);
- ``warm``: a replan from the unexecuted tail of the cold call's chunk (``prev_actions`` =
  its actions after ``steps_per_call``), with its probe row where the model has one.

Each tree runs in its own process (its ``geco`` first on ``PYTHONPATH``), the trees taking
turns round by round, so a ratio compares runs made minutes apart on the same machine.

    python -m benchmarks.method.call_timing                       # this checkout
    python -m benchmarks.method.call_timing --tree base=/tmp/base # and another, side by side
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MODEL_PATH = Path("models") / "geco-metaworld-mt10"  # each tree its own copy
MODEL = ROOT / MODEL_PATH
VARIANTS = ("cold", "forced", "warm")


@dataclass(frozen=True)
class Timing:
    """One variant in one round: median and mean wall time, median thread CPU time per call,
    mean NFE. Time follows NFE in the means (a median call is a typical call, not the mean
    NFE's)."""

    p50_ms: float
    cpu_p50_ms: float
    mean_nfe: float
    mean_ms: float = 0.0


def measure(model: Path, layouts: int, repeats: int, seed: int) -> dict[str, Timing]:
    """The variants' timings in this process (whichever ``geco`` it imports)."""
    import numpy as np
    import torch

    from geco.policy import GeCOPolicy

    try:
        from geco.policy import PolicyRequest
    except ImportError:  # a tree from before the rename
        from geco.policy import InferenceRequest as PolicyRequest  # type: ignore[attr-defined]
    from geco.sim.envs import MT10, TaskEnv, observation

    torch.set_num_threads(1)
    policy = GeCOPolicy.from_checkpoint(model)
    spc = policy.cfg.action.steps_per_call
    calls = []
    for i in range(layouts):
        task = list(MT10)[i % len(MT10)]
        obs = observation(TaskEnv(task).reset(seed * 1000 + i), task)
        (cold,) = policy.infer([PolicyRequest(obs, seed=i)])
        calls.append(
            {
                "cold": PolicyRequest(obs, seed=i),
                "forced": PolicyRequest(obs, seed=i, tolerance=0.0),
                "warm": PolicyRequest(obs, seed=i, prev_actions=cold.actions[spc:]),
            }
        )
    times: dict[str, list[float]] = {v: [] for v in VARIANTS}
    cpu: dict[str, list[float]] = {v: [] for v in VARIANTS}
    nfe: dict[str, list[int]] = {v: [] for v in VARIANTS}
    for _ in range(repeats):
        for requests in calls:
            for variant in VARIANTS:
                started, started_cpu = time.perf_counter(), time.thread_time()
                (out,) = policy.infer([requests[variant]])
                cpu[variant].append(time.thread_time() - started_cpu)
                times[variant].append(time.perf_counter() - started)
                nfe[variant].append(out.nfe)
    return {
        v: Timing(
            float(np.median(times[v]) * 1e3),
            float(np.median(cpu[v]) * 1e3),
            float(np.mean(nfe[v])),
            float(np.mean(times[v]) * 1e3),
        )
        for v in VARIANTS
    }


def run_tree(path: Path, layouts: int, repeats: int, seed: int) -> dict[str, Timing]:
    """``measure`` in a fresh process that imports ``geco`` from ``path``."""
    env = {**os.environ, "PYTHONPATH": f"{path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    args = ["--worker", "--layouts", str(layouts), "--repeats", str(repeats), "--seed", str(seed)]
    done = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), *args, "--model", str(path / MODEL_PATH)],
        env=env,
        capture_output=True,
        text=True,
        timeout=1800,
        check=True,
        cwd=path,
    )
    raw = json.loads(done.stdout.strip().splitlines()[-1])
    return {v: Timing(**raw[v]) for v in VARIANTS}


def report(results: dict[str, list[dict[str, Timing]]]) -> str:
    names = list(results)
    lines = [
        "| tree | variant | wall p50 ms | wall mean ms | CPU p50 ms | NFE | mean ms per NFE |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for name in names:
        for v in VARIANTS:
            ms = statistics.median(r[v].p50_ms for r in results[name])
            mean = statistics.median(r[v].mean_ms for r in results[name])
            cpu = statistics.median(r[v].cpu_p50_ms for r in results[name])
            nfe = statistics.mean(r[v].mean_nfe for r in results[name])
            lines.append(
                f"| {name} | {v} | {ms:.3f} | {mean:.3f} | {cpu:.3f} | {nfe:.2f} | "
                f"{mean / nfe:.3f} |"
            )
    lines.append("")
    for clock in ("mean_ms", "p50_ms", "cpu_p50_ms"):
        for name in names:
            rounds = results[name]
            ratio_t = [getattr(r["cold"], clock) / getattr(r["forced"], clock) for r in rounds]
            ratio_n = rounds[0]["cold"].mean_nfe / rounds[0]["forced"].mean_nfe
            lines.append(
                f"{name} ({clock}): early exit / forced K_max: time "
                f"{statistics.median(ratio_t):.3f} (rounds {_list(ratio_t)}), NFE {ratio_n:.3f}; "
                f"time / NFE {statistics.median(ratio_t) / ratio_n:.3f}"
            )
        base = names[-1]
        for name in names[:-1]:
            for v in VARIANTS:
                per_round = [
                    getattr(a[v], clock) / getattr(b[v], clock)
                    for a, b in zip(results[name], results[base], strict=True)
                ]
                lines.append(
                    f"{name} / {base}, {v} {clock}: {statistics.median(per_round):.3f} "
                    f"(rounds {_list(per_round)})"
                )
    return "\n".join(lines)


def _list(values: list[float]) -> str:
    return ", ".join(f"{x:.3f}" for x in values)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", action="append", default=[], metavar="NAME=PATH")
    parser.add_argument("--layouts", type=int, default=20, help="observations (MT10 layouts)")
    parser.add_argument("--repeats", type=int, default=10, help="calls per observation")
    parser.add_argument("--rounds", type=int, default=3, help="turns each tree takes")
    parser.add_argument("--model", type=Path, default=MODEL)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        timings = measure(args.model, args.layouts, args.repeats, args.seed)
        print(json.dumps({v: t.__dict__ for v, t in timings.items()}))
        return 0
    trees = {"this": ROOT}
    for spec in args.tree:
        name, _, path = spec.partition("=")
        trees[name] = Path(path).resolve()
    results: dict[str, list[dict[str, Timing]]] = {name: [] for name in trees}
    for r in range(args.rounds):
        for name, path in trees.items():
            results[name].append(run_tree(path, args.layouts, args.repeats, args.seed))
            print(f"round {r + 1}/{args.rounds}: {name} done", file=sys.stderr, flush=True)
    print(report(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
