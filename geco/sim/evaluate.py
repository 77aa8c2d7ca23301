"""Evaluation of a planner on a task list: processes and the summary of its episodes.

``EvalPool`` keeps evaluation processes (one torch thread each) alive between evaluations, with
their planners and envs, so a benchmark pays process start-up and env construction once.
Episodes are dealt round-robin to the processes.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from geco.sim.planner import Planner, PlannerSpec, make_planner
from geco.sim.rollout import EpisodeResult, EpisodeSpec, EvalSettings, episode_specs, rollout


def _spec_key(spec: PlannerSpec) -> tuple[object, ...]:
    """A planner is rebuilt when its checkpoint files change."""
    folder = Path(spec.target)
    stamps = (
        tuple(f.stat().st_mtime_ns for f in sorted(folder.glob("*"))) if folder.is_dir() else ()
    )
    return (spec, stamps)


def _serve(jobs: Any, out: Any, worker: int) -> None:
    import torch

    torch.set_num_threads(1)  # one core per evaluation process
    planners: dict[tuple[object, ...], Planner] = {}
    while (job := jobs.get()) is not None:
        spec, specs, settings = job
        try:
            key = _spec_key(spec)
            if key not in planners:
                planners[key] = make_planner(spec)
            results = rollout(
                planners[key], specs, settings, lambda r: out.put(("tick", worker, r.success))
            )
            out.put(("result", worker, results))
        except Exception:  # reported to the parent, which raises
            out.put(("error", worker, traceback.format_exc()))


class EvalPool:
    """``workers`` persistent evaluation processes; use as a context manager."""

    def __init__(self, workers: int) -> None:
        ctx = mp.get_context("spawn")
        self.workers = workers
        self._out = ctx.Queue()
        self._jobs = [ctx.Queue() for _ in range(workers)]
        self._procs = [
            ctx.Process(target=_serve, args=(q, self._out, w), daemon=True)
            for w, q in enumerate(self._jobs)
        ]
        for proc in self._procs:
            proc.start()

    def run(
        self,
        spec: PlannerSpec,
        specs: Sequence[EpisodeSpec],
        settings: EvalSettings,
        tick: Callable[[bool], None],
    ) -> list[EpisodeResult]:
        for w, jobs in enumerate(self._jobs):
            jobs.put((spec, list(specs[w :: self.workers]), settings))
        parts: dict[int, list[EpisodeResult]] = {}
        while len(parts) < self.workers:
            try:
                kind, worker, payload = self._out.get(timeout=5.0)
            except queue.Empty:
                if any(not p.is_alive() for p in self._procs):
                    raise RuntimeError("an evaluation process died") from None
                continue
            if kind == "tick":
                tick(payload)
            elif kind == "result":
                parts[worker] = payload
            else:
                raise RuntimeError(f"evaluation process {worker} failed:\n{payload}")
        by_spec = {(r.task, r.seed, r.shift): r for part in parts.values() for r in part}
        return [by_spec[(s.task, s.seed, s.shift)] for s in specs]

    def close(self) -> None:
        for jobs in self._jobs:
            jobs.put(None)
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()

    def __enter__(self) -> EvalPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_episodes(
    spec: PlannerSpec,
    specs: Sequence[EpisodeSpec],
    settings: EvalSettings,
    desc: str = "eval",
    planner: Planner | None = None,
    pool: EvalPool | None = None,
) -> tuple[list[EpisodeResult], float]:
    """Run ``specs``: on ``pool``, on ``settings.workers`` new processes, or (one worker) here
    with ``planner`` if given. Returns the results in ``specs`` order and the wall seconds."""
    started = time.perf_counter()
    bar = tqdm(total=len(specs), desc=desc, unit="ep", disable=not settings.progress)
    counts = [0, 0]  # finished, succeeded

    def tick(success: bool) -> None:
        counts[0] += 1
        counts[1] += bool(success)
        bar.update(1)
        bar.set_postfix(success=f"{counts[1] / counts[0]:.2f}", refresh=False)

    try:
        if pool is not None:
            results = pool.run(spec, specs, settings, tick)
        elif settings.workers == 1:
            local = planner or make_planner(spec)
            results = rollout(local, specs, settings, lambda r: tick(r.success))
        else:
            with EvalPool(settings.workers) as fresh:
                results = fresh.run(spec, specs, settings, tick)
    finally:
        bar.close()
    return results, time.perf_counter() - started


def summarize(results: Sequence[EpisodeResult], wall: float) -> dict[str, Any]:
    """Per task and on average: success rate, mean NFE per call, planning calls, seconds."""
    per_task: dict[str, dict[str, float | int]] = {}
    for task in dict.fromkeys(r.task for r in results):
        rs = [r for r in results if r.task == task]
        nfe = [n for r in rs for n in r.nfe]
        per_task[task] = {
            "episodes": len(rs),
            "success": round(float(np.mean([r.success for r in rs])), 4),
            "mean_nfe": round(float(np.mean(nfe)), 3),
            "calls": len(nfe),
            "mean_steps": round(float(np.mean([r.steps for r in rs])), 1),
            "seconds": round(sum(r.seconds for r in rs), 2),
        }
    nfe = [n for r in results for n in r.nfe]
    steps = sum(r.steps for r in results)
    converged = sum(r.converged for r in results)
    return {
        "per_task": per_task,
        "mean": {
            "success": round(float(np.mean([t["success"] for t in per_task.values()])), 4),
            "mean_nfe": round(float(np.mean(nfe)), 3),
            "calls": len(nfe),
            "converged_fraction": round(converged / max(len(nfe), 1), 4),
            "episodes": len(results),
            "wall_seconds": round(wall, 2),
            "env_steps": steps,
            "env_steps_per_second": round(steps / max(wall, 1e-9), 1),
        },
    }


def evaluate(
    spec: PlannerSpec, settings: EvalSettings, desc: str = "eval", pool: EvalPool | None = None
) -> tuple[dict[str, Any], list[EpisodeResult]]:
    """Evaluate on ``settings.tasks``: the summary (with settings and planner) and episodes."""
    planner = make_planner(spec)
    specs = episode_specs(settings.tasks, settings.episodes, settings.seed)
    results, wall = run_episodes(spec, specs, settings, desc, planner, pool)
    summary = summarize(results, wall)
    summary["settings"] = {**asdict(settings), "tasks": list(settings.tasks)}
    summary["planner"] = {**asdict(planner.info), "target": spec.target}
    summary["mean"]["max_steps"] = settings.max_steps or planner.info.max_steps
    summary["mean"]["tolerance"] = (
        settings.tolerance if settings.tolerance is not None else planner.info.tolerance
    )
    return summary, results
