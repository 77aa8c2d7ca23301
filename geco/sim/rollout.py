"""Closed-loop rollouts: many envs stepped side by side, one batched planning call per round.

Every active episode replans at the same moment (each executes ``steps_per_call`` actions of its
chunk, 8 of 16 by default), so one ``Planner.plan`` call serves the whole batch; a finished
episode's slot is refilled from the queue at the next round. An episode succeeds if
``info["success"]`` is set at any step; it stops there or after ``episode_steps`` steps.

Determinism: an episode's layout comes from its seed (``EVAL_SEED_BASE + seed + index``) and
planning call j of it draws its noise from ``layout_seed * 1024 + j``; the batch composition
is fixed by (episodes, batch, workers), so the same settings give identical results.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

from geco.sim.chunking import rollout_chunked
from geco.sim.envs import TaskEnv
from geco.sim.episodes import (
    CALL_SEED_STRIDE,
    Chunking,
    EpisodeResult,
    EpisodeSpec,
    EvalSettings,
    episode_specs,
    return_env,
    take_env,
)
from geco.sim.planner import Planner, PlanParams
from geco.sim.shifts import reset
from geco.sim.views import Views

#: The evaluation's types, importable from here as from ``geco.sim.episodes``.
__all__ = [
    "CALL_SEED_STRIDE",
    "Chunking",
    "EpisodeResult",
    "EpisodeSpec",
    "EvalSettings",
    "episode_specs",
    "rollout",
]


def rollout(
    planner: Planner,
    specs: Sequence[EpisodeSpec],
    settings: EvalSettings,
    tick: Callable[[EpisodeResult], None] = lambda _: None,
) -> list[EpisodeResult]:
    """Run ``specs`` to completion, ``settings.batch`` at a time; results in ``specs`` order."""
    if settings.chunking is not None:
        return rollout_chunked(planner, specs, settings, settings.chunking, tick)
    steps_per_call = planner.info.steps_per_call
    views = Views.of(planner.info.features, settings.jpeg_quality, settings.jpeg_subsampling)
    pending = deque(enumerate(specs))
    active: list[tuple[int, EpisodeResult, TaskEnv, np.ndarray]] = []
    done: dict[int, EpisodeResult] = {}
    while pending or active:
        while pending and len(active) < settings.batch:
            index, spec = pending.popleft()
            env = take_env(spec.task)
            result = EpisodeResult(
                spec.task, spec.seed, residuals=[] if settings.trace else None, shift=spec.shift
            )
            active.append((index, result, env, reset(env, spec.seed, spec.shift)))
        started = time.perf_counter()
        params = [
            PlanParams(
                seed=r.seed * CALL_SEED_STRIDE + len(r.nfe),
                max_steps=settings.max_steps,
                tolerance=settings.tolerance,
            )
            for _, r, _, _ in active
        ]
        observations = [views.observe(e, s, r.task, r.shift) for _, r, e, s in active]
        outputs = planner.plan(observations, params)
        share = (time.perf_counter() - started) / len(active)
        still: list[tuple[int, EpisodeResult, TaskEnv, np.ndarray]] = []
        for (index, result, env, state), out in zip(active, outputs, strict=True):
            began = time.perf_counter()
            result.nfe.append(int(out.nfe))
            result.scores.append(float(out.ood_score))
            result.converged += bool(out.converged)
            if result.residuals is not None:
                result.residuals.append([float(r) for r in out.residual_norms])
            for action in out.actions[:steps_per_call]:
                state, success = env.step(action)
                result.steps += 1
                if success or result.steps >= settings.episode_steps:
                    result.success = success
                    break
            result.seconds += share + time.perf_counter() - began
            if result.success or result.steps >= settings.episode_steps:
                done[index] = result
                return_env(result.task, env)
                tick(result)
            else:
                still.append((index, result, env, state))
        active = still
    return [done[i] for i in range(len(specs))]
