"""Closed-loop rollouts with chunk hand-over under inference delay: warm starts, real-time
chunking and the baselines they are compared with (``benchmarks/metaworld/warm.py``).

Timeline (``steps_per_call`` s = 8 of a 16-action chunk, delay d): observation j is taken
at step t_j; while the call computes, the robot executes d more actions of the chunk it holds;
the reply is aligned to t_j, so the robot continues from its index d. Per round it therefore
executes ``prev[:d]`` (old) and ``new[d:s]`` (s − d new actions), then observes again; what
it holds then, ``new[s:]`` (n = H − s actions), is the next call's ``prev_actions``. The first
call of an episode has nothing to execute meanwhile: the robot waits, then runs ``new[:s]``.
With d = 0 and ``naive`` this is exactly ``geco.sim.rollout``'s plain loop.

Hand-over modes (``Chunking.mode``): ``naive`` takes the new chunk as it is; ``average`` is
LeRobot's async aggregation (``weighted_average``: ``0.3·old + 0.7·new`` on the actions both
chunks cover); ``warm`` sends ``prev_actions`` and ``inference_delay = d``: GeCO holds the
first d exactly and optimises the rest to continue from them (rectified flow: SDEdit start).

Boundary jump: at each hand-over, ``‖a_first_new − a_last_executed‖₂`` in robot units, where
a_first_new is the first action the robot executes from the new reply (index d) and
a_last_executed the action executed just before it (``prev[d−1]``, or for d = 0 the last
action of the previous round); averaged over the hand-overs an episode reaches.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from geco.sim.envs import TaskEnv
from geco.sim.episodes import (
    CALL_SEED_STRIDE,
    Chunking,
    EpisodeResult,
    EpisodeSpec,
    EvalSettings,
    return_env,
    take_env,
)
from geco.sim.planner import Planner, PlanParams
from geco.sim.shifts import reset
from geco.sim.views import Views


@dataclass
class _Episode:
    index: int
    result: EpisodeResult
    env: TaskEnv
    state: np.ndarray
    held: np.ndarray | None = None  # the unexecuted actions of the current chunk [n, D]
    last: np.ndarray | None = None  # the last action executed


def rollout_chunked(
    planner: Planner,
    specs: Sequence[EpisodeSpec],
    settings: EvalSettings,
    chunking: Chunking,
    tick: Callable[[EpisodeResult], None] = lambda _: None,
) -> list[EpisodeResult]:
    """Like ``geco.sim.rollout.rollout``, with ``chunking``'s hand-over and delay."""
    s = planner.info.steps_per_call
    d = chunking.delay
    if d > s or s + d > planner.info.horizon:
        raise ValueError(f"delay {d} needs d ≤ steps_per_call {s} and s + d ≤ the horizon")
    views = Views.of(planner.info.features, settings.jpeg_quality, settings.jpeg_subsampling)
    pending = deque(enumerate(specs))
    active: list[_Episode] = []
    done: dict[int, EpisodeResult] = {}
    while pending or active:
        while pending and len(active) < settings.batch:
            index, spec = pending.popleft()
            env = take_env(spec.task)
            trace: list[list[float]] | None = [] if settings.trace else None
            result = EpisodeResult(
                spec.task,
                spec.seed,
                residuals=trace,
                probe_residuals=[] if trace is not None else None,
                shift=spec.shift,
            )
            active.append(_Episode(index, result, env, reset(env, spec.seed, spec.shift)))
        started = time.perf_counter()
        params = []
        for e in active:
            warm = chunking.mode == "warm" and e.held is not None
            params.append(
                PlanParams(
                    seed=e.result.seed * CALL_SEED_STRIDE + len(e.result.nfe),
                    max_steps=chunking.warm_max_steps or settings.max_steps
                    if warm
                    else settings.max_steps,
                    tolerance=(
                        chunking.warm_tolerance
                        if warm and chunking.warm_tolerance is not None
                        else settings.tolerance
                    ),
                    prev_actions=e.held if warm else None,
                    inference_delay=d if warm else 0,
                )
            )
        outputs = planner.plan(
            [views.observe(e.env, e.state, e.result.task, e.result.shift) for e in active], params
        )
        share = (time.perf_counter() - started) / len(active)
        still: list[_Episode] = []
        for e, out in zip(active, outputs, strict=True):
            began = time.perf_counter()
            r = e.result
            r.nfe.append(int(out.nfe))
            r.scores.append(float(out.ood_score))
            r.converged += bool(out.converged)
            r.probe_nfe.append(int(getattr(out, "probe_nfe", 0)))
            r.warm += bool(getattr(out, "warm_started", False))
            if r.residuals is not None and r.probe_residuals is not None:
                r.residuals.append([float(x) for x in out.residual_norms])
                probe = getattr(out, "probe_residual_norms", ())
                r.probe_residuals.append([float(x) for x in probe])
            new = np.asarray(out.actions, dtype=np.float32)
            if e.held is None:  # first call: the robot waited, then runs the chunk from 0
                plan, first = new[:s], None
            else:
                held = e.held
                chunk = new.copy()
                if chunking.mode == "average":
                    k = min(len(held), len(chunk))
                    w = chunking.old_weight
                    chunk[d:k] = w * held[d:k] + (1.0 - w) * chunk[d:k]
                plan = np.concatenate([held[:d], chunk[d:s]])
                first = d  # index in ``plan`` of the first action from the new reply
                tail = chunk
            finished = False
            for i, action in enumerate(plan):
                if e.last is not None:
                    step = float(np.linalg.norm(action - e.last))
                    if i == (first if first is not None else 0):
                        r.jumps.append(step)  # a hand-over (the first call has none: no last)
                    else:
                        r.inner_jump_sum += step
                        r.inner_pairs += 1
                e.state, success = e.env.step(action)
                e.last = action
                r.steps += 1
                if success or r.steps >= settings.episode_steps:
                    r.success = bool(success)
                    finished = True
                    break
            e.held = (new if e.held is None else tail)[s:].copy()
            r.seconds += share + time.perf_counter() - began
            if finished:
                done[e.index] = r
                return_env(r.task, e.env)
                tick(r)
            else:
                still.append(e)
        active = still
    return [done[i] for i in range(len(specs))]
