"""Should the server warm-start a stock openpi client's session by itself? Measured.

The stock openpi client sends observations only: it never says how many actions of the last
chunk it executed, so a server that warm-starts its session must assume a replanning interval
(the model's ``steps_per_call``) and send itself ``prev_actions`` = the last reply's actions
after it. This measures what that would give and cost, in process, on the bundled model and
MT10 layouts no table or calibration used:

- ``cold``: what the stock client gets today (every call from noise);
- ``session``: the server-side warm start, assuming ``steps_per_call``;
- ``client``: the client sends its true unexecuted tail (what ``ActionChunkBroker`` does).

Each for clients that replan every ``--intervals`` actions (the model's 8, and others: the
harm to clients whose interval the server cannot know). Per cell: success, NFE per call and
the rate of the per-call ``ood`` flag on these in-distribution episodes.

    python -m benchmarks.metaworld.session_warm --episodes 5
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
RESULTS = Path(__file__).resolve().parent / "results" / "session_warm.json"
SEED_OFFSET = 900_000  # layouts above EVAL_SEED_BASE no other table or calibration uses
MODES = ("cold", "session", "client")


@dataclass(frozen=True)
class Cell:
    mode: str
    interval: int
    episodes: int
    success: float
    nfe_per_call: float
    ood_flag_rate: float


def run_episode(policy, task: str, seed: int, mode: str, interval: int, steps: int):
    """(success, NFE per call, ood flags per call) of one episode."""
    from geco.policy import PolicyRequest
    from geco.sim.envs import TaskEnv, observation

    spc = policy.cfg.action.steps_per_call
    env = TaskEnv(task)
    state = env.reset(seed)
    last = None
    nfe, flags = [], []
    done = 0
    success = False
    call = 0
    while done < steps and not success:
        prev = None
        if last is not None and mode == "session":
            prev = last[spc:]
        elif last is not None and mode == "client":
            prev = last[interval:] if interval < len(last) else None
        request = PolicyRequest(
            observation(state, task), seed=seed * 1000 + call, prev_actions=prev
        )
        (out,) = policy.infer([request])
        call += 1
        nfe.append(out.nfe)
        flags.append(out.ood)
        last = out.actions
        for action in out.actions[:interval]:
            state, success = env.step(action)
            done += 1
            if success or done >= steps:
                break
    return success, nfe, flags


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "geco-metaworld-mt10")
    parser.add_argument("--episodes", type=int, default=5, help="per task, per cell")
    parser.add_argument("--intervals", default="4,8,12", help="client replanning intervals")
    parser.add_argument("--episode-steps", type=int, default=200)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    import torch

    from geco.policy import GeCOPolicy
    from geco.sim.envs import EVAL_SEED_BASE, MT10

    torch.set_num_threads(1)
    policy = GeCOPolicy.from_checkpoint(args.model)
    intervals = [int(x) for x in args.intervals.split(",")]
    cells: list[Cell] = []
    started = time.perf_counter()
    for interval in intervals:
        for mode in MODES:
            wins, nfe, flags = [], [], []
            for t, task in enumerate(MT10):
                for e in range(args.episodes):
                    seed = EVAL_SEED_BASE + SEED_OFFSET + t * 1000 + e
                    ok, n, f = run_episode(policy, task, seed, mode, interval, args.episode_steps)
                    wins.append(ok)
                    nfe += n
                    flags += f
            cell = Cell(
                mode, interval, len(wins), float(np.mean(wins)), float(np.mean(nfe)),
                float(np.mean(flags)),
            )  # fmt: skip
            cells.append(cell)
            print(
                f"interval {interval:2d} {mode:8s}: success {cell.success:.3f} "
                f"({len(wins)} episodes), NFE/call {cell.nfe_per_call:.2f}, "
                f"ood flag rate {cell.ood_flag_rate:.3f}  [{time.perf_counter() - started:.0f} s]",
                flush=True,
            )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(
        json.dumps(
            {
                "model": str(
                    args.model.relative_to(ROOT) if args.model.is_relative_to(ROOT) else args.model
                ),
                "episodes_per_task": args.episodes,
                "episode_steps": args.episode_steps,
                "cells": [asdict(c) for c in cells],
            },
            indent=2,
        )
        + "\n"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
