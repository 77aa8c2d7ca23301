"""Expert demonstrations with fresh layouts, successful episodes only, as a geco dataset.

Each task tries layout seeds ``seed, seed + 1, …`` in rounds until it has the requested number
of successes (or ``attempts_factor ×`` that many tries). Every episode is a pure function of its
seed, so the kept set — the successes with the smallest seeds — is the same for any number of
worker processes. A demonstration ends at the first step whose ``info["success"]`` is set;
evaluation stops there too.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from geco.data import DatasetWriter
from geco.sim.envs import ACTION_DIM, EVAL_SEED_BASE, PROMPTS, TaskEnv, expert, features

BLOCK = 5  # episodes per job: the granularity of work sharing and of the progress bar
_ENVS: dict[str, TaskEnv] = {}


@dataclass(frozen=True)
class Demo:
    task: str
    seed: int
    states: np.ndarray  # [L, 39] float32, the state before each action
    actions: np.ndarray  # [L, 4] float32, clipped to the action space


def _attempt_block(task: str, seeds: Sequence[int], max_steps: int) -> tuple[list[Demo], int]:
    """Run the expert on each seed; the successful demos and the steps simulated."""
    from geco.sim.envs import quiet_experts

    quiet_experts()
    if task not in _ENVS:  # one env per task and process: building one takes ~0.2 s
        _ENVS[task] = TaskEnv(task)
    env, policy = _ENVS[task], expert(task)
    demos, steps = [], 0
    for seed in seeds:
        state = env.reset(seed)
        states, actions, success = [], [], False
        for _ in range(min(max_steps, env.max_path_length)):
            action = np.clip(policy.get_action(state), -1.0, 1.0).astype(np.float32)
            states.append(state.astype(np.float32))
            actions.append(action)
            state, success = env.step(action)
            if success:
                break
        steps += len(actions)
        if success:
            demos.append(Demo(task, int(seed), np.stack(states), np.stack(actions)))
    return demos, steps


def _job(args: tuple[str, tuple[int, ...], int]) -> tuple[str, list[Demo], int, int]:
    task, seeds, max_steps = args
    demos, steps = _attempt_block(task, seeds, max_steps)
    return task, demos, len(seeds), steps


def _run_jobs(
    jobs: list[tuple[str, tuple[int, ...], int]], workers: int
) -> Iterator[tuple[str, list[Demo], int, int]]:
    if workers <= 1:
        yield from map(_job, jobs)
        return
    with mp.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(_job, jobs)


def collect(
    tasks: Sequence[str],
    episodes: int,
    output: str | os.PathLike[str],
    seed: int = 0,
    workers: int = 1,
    max_steps: int = 500,
    attempts_factor: int = 3,
    progress: bool = True,
) -> dict[str, object]:
    """Collect ``episodes`` successful demos per task into the dataset folder ``output``."""
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1, got {episodes}")
    if not 0 <= seed < EVAL_SEED_BASE - attempts_factor * episodes:
        raise ValueError(
            f"demonstration seeds must stay below {EVAL_SEED_BASE} (the evaluation layouts); "
            f"got --seed {seed}"
        )
    unknown = [t for t in tasks if t not in PROMPTS]
    if unknown:
        raise ValueError(f"unknown tasks {unknown}")
    started = time.perf_counter()
    kept: dict[str, list[Demo]] = {t: [] for t in tasks}
    tried = dict.fromkeys(tasks, 0)
    steps = dict.fromkeys(tasks, 0)
    bar = tqdm(total=episodes * len(tasks), desc="collect", unit="demo", disable=not progress)
    while True:
        jobs = []
        for task in tasks:
            need = episodes - len(kept[task])
            budget = attempts_factor * episodes - tried[task]
            first = seed + tried[task]
            count = min(need, budget)
            for start in range(0, count, BLOCK):
                block = range(first + start, first + min(start + BLOCK, count))
                jobs.append((task, tuple(block), max_steps))
            tried[task] += max(count, 0)
        if not jobs:
            break
        for task, demos, _, simulated in _run_jobs(jobs, workers):
            kept[task] += demos
            steps[task] += simulated
            bar.update(min(len(demos), episodes - (len(kept[task]) - len(demos))))
    bar.close()
    writer = DatasetWriter(features(), action_dim=ACTION_DIM)
    per_task: dict[str, dict[str, float | int]] = {}
    seeds: dict[str, list[int]] = {}
    for task in tasks:
        demos = sorted(kept[task], key=lambda d: d.seed)[:episodes]
        if not demos:
            raise ValueError(f"{task}: the expert succeeded on none of {tried[task]} layouts")
        for demo in demos:
            writer.add_episode(
                {"observation/state": demo.states, "prompt": PROMPTS[task]}, demo.actions
            )
        seeds[task] = [d.seed for d in demos]
        per_task[task] = {
            "episodes": len(demos),
            "attempts": tried[task],
            "expert_success": round(len(kept[task]) / max(tried[task], 1), 4),
            "mean_length": round(float(np.mean([len(d.actions) for d in demos])), 1),
        }
    seconds = time.perf_counter() - started
    total_steps = sum(steps.values())
    info = {
        "source": "geco.sim.collect",
        "tasks": list(tasks),
        "seed": seed,
        "max_steps": max_steps,
        "seeds": seeds,
        "per_task": per_task,
    }
    folder = writer.save(output, info=info)
    return {
        "output": str(folder),
        "episodes": sum(int(v["episodes"]) for v in per_task.values()),
        "steps_simulated": total_steps,
        "seconds": round(seconds, 2),
        "steps_per_second": round(total_steps / max(seconds, 1e-9), 1),
        "per_task": per_task,
    }
