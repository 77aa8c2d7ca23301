"""Section 4: adaptive compute in wall time, on observations recorded from Meta-World rollouts.

The bundled model drives a few Meta-World episodes (``geco.sim``) and every observation it
plans on is recorded. On those, in-process and one call at a time (variants taking turns per
observation): GeCO with early exit (the checkpoint's τ and K_max), the same model forced to
K_max (τ = 0, never converges), and rectified flow at its fixed step counts. The RF network is
the bundled backbone made time-conditioned (a time-embedding MLP added), with random weights:
a fixed-step Euler sampler costs the same whatever its weights, so its wall time is honest even
though its actions are not; RF success rates come from ``benchmarks/metaworld/RESULTS.md``.
RF is timed as served (N Euler steps + the flow-matching-loss OOD proxy, one more field
evaluation) and as sampling alone. A batched pass over all observations shows that network
rows evaluated equal Σ NFE under per-sample early exit.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from common import Profile, summarize

from geco.policy import GeCOPolicy, InferenceRequest
from geco.sampler import rf_euler_sample
from geco.sim.envs import MT10, TaskEnv, observation
from models import rf_model

#: Success rates of benchmarks/metaworld/RESULTS.md (Table 1, MT10, 50 episodes per task).
SUCCESS = {"geco_early_exit": 0.962, "geco_forced_kmax": 0.962, "rf_5": 0.974, "rf_10": 0.974}
MATCHED_RF = "rf_5"  # RF's fewest measured steps already match GeCO's success (0.974 ≥ 0.962)
RF_STEPS = (5, 10)


def record(policy: GeCOPolicy, tasks: int, calls: int, seed: int = 0) -> list[dict[str, Any]]:
    """Observations the bundled policy planned on while rolling out ``tasks`` MT10 tasks."""
    recorded = []
    steps_per_call = policy.cfg.action.steps_per_call
    for t, task in enumerate(list(MT10)[:tasks]):
        env = TaskEnv(task)
        state = env.reset(seed + t)
        for c in range(calls):
            obs = observation(state, task)
            recorded.append(obs)
            out = policy.infer([InferenceRequest(obs, seed=seed * 1000 + t * 100 + c)])[0]
            success = False
            for action in out.actions[:steps_per_call]:
                state, success = env.step(action)
                if success:
                    break
            if success:
                break
    return recorded


def _variants(policy: GeCOPolicy, rf: GeCOPolicy) -> dict[str, Callable[[dict, int], int]]:
    """name → ``run(obs, seed) -> field evaluations`` for one planning call."""
    def geco(tolerance: float | None) -> Callable[[dict, int], int]:
        def run(obs: dict, seed: int) -> int:
            return policy.infer([InferenceRequest(obs, seed=seed, tolerance=tolerance)])[0].nfe

        return run

    def rf_served(n: int) -> Callable[[dict, int], int]:
        def run(obs: dict, seed: int) -> int:
            rf.infer([InferenceRequest(obs, max_steps=n, seed=seed)])
            return n + 1  # + the OOD proxy's evaluation

        return run

    def rf_sampling(n: int) -> Callable[[dict, int], int]:
        @torch.inference_mode()
        def run(obs: dict, seed: int) -> int:
            cond = rf.encode([obs])
            x = rf_euler_sample(rf.model.rf_field, rf.initial_noise(seed)[None], cond, n)
            rf.normalizer.unnormalize_actions(x).numpy()
            return n

        return run

    out = {"geco_early_exit": geco(None), "geco_forced_kmax": geco(0.0)}
    for n in RF_STEPS:
        out[f"rf_{n}"] = rf_served(n)
        out[f"rf_{n}_sampling_only"] = rf_sampling(n)
    return out


def _batched(policy: GeCOPolicy, rf: GeCOPolicy, obs: list[dict]) -> dict[str, Any]:
    """One call over every recorded observation: rows the network evaluated vs Σ NFE."""
    out: dict[str, Any] = {}
    for name, who, kwargs in (
        ("geco_early_exit", policy, {}),
        ("geco_forced_kmax", policy, {"tolerance": 0.0}),
        *((f"rf_{n}", rf, {"max_steps": n}) for n in RF_STEPS),
    ):
        before = who.rows_evaluated
        started = time.perf_counter()
        outputs = who.infer([InferenceRequest(o, seed=i, **kwargs) for i, o in enumerate(obs)])
        ms = (time.perf_counter() - started) * 1e3
        out[name] = {
            "batch": len(obs),
            "sum_nfe": int(sum(o.nfe for o in outputs)),
            "rows_evaluated": int(who.rows_evaluated - before),  # sampling rows (RF: no proxy)
            "ms": round(ms, 2),
        }
    return out


def measure(profile: Profile, policy: GeCOPolicy) -> dict[str, Any]:
    obs = record(policy, profile.tasks, profile.calls_per_episode)
    cfg, model = rf_model()
    rf = GeCOPolicy(cfg, model, policy.device)
    runs = _variants(policy, rf)
    names = list(runs)
    for name in names:  # warm-up
        runs[name](obs[0], 0)
    ms: dict[str, list[float]] = {n: [] for n in names}
    nfe: dict[str, list[int]] = {n: [] for n in names}
    for rep in range(profile.adaptive_repeats):
        for i, o in enumerate(obs):
            shift = (rep * len(obs) + i) % len(names)
            for name in names[shift:] + names[:shift]:
                started = time.perf_counter()
                evaluations = runs[name](o, rep * 10_000 + i)
                ms[name].append((time.perf_counter() - started) * 1e3)
                nfe[name].append(evaluations)
    per_call = {
        n: {**summarize(ms[n]), "mean_field_evals": round(float(np.mean(nfe[n])), 2)}
        for n in names
    }
    for n, s in SUCCESS.items():
        per_call[n]["success_metaworld"] = s
    return {
        "observations": len(obs),
        "tasks": list(MT10)[: profile.tasks],
        "k_max": policy.cfg.sampler.max_steps,
        "tolerance": policy.cfg.sampler.tolerance,
        "matched_rf": MATCHED_RF,
        "per_call": per_call,
        "batched": _batched(policy, rf, obs),
    }
