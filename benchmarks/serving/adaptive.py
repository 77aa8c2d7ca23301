"""Section 4: adaptive compute in wall time, on observations recorded from Meta-World rollouts.

The bundled model drives a few Meta-World episodes (``geco.sim``) and every observation it
plans on is recorded. On those, in-process and one call at a time (variants taking turns per
observation): GeCO with early exit (the checkpoint's τ and K_max), the same model forced to
K_max (τ = 0, never converges), and rectified flow at its fixed step counts. The RF network is
the bundled backbone made time-conditioned (a time-embedding MLP added), with random weights:
a fixed-step Euler sampler costs the same whatever its weights, so its wall time is honest even
though its actions are not; RF success rates come from ``benchmarks/metaworld/RESULTS.md``.
RF is timed as served (N Euler steps + the flow-matching-loss OOD proxy, one more field
evaluation) and as sampling alone. τ is read from the checkpoint; GeCO is compared with the RF
step count whose Meta-World success first matches GeCO's at that τ (``matched_rf``). A batched
pass over all observations shows that network rows evaluated equal Σ NFE under per-sample early
exit.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from benchmarks.serving.common import LatencySummary, Profile, summarize
from benchmarks.serving.models import rf_model
from geco.policy import GeCOPolicy, PolicyRequest
from geco.sampler import rf_euler_sample
from geco.sim.envs import MT10, TaskEnv, observation

#: RF success by Euler steps: benchmarks/metaworld/RESULTS.md, Table 1 (MT10, 50 episodes/task).
RF_SUCCESS = {5: 0.974, 10: 0.974, 20: 0.980}
RF_STEPS = tuple(RF_SUCCESS)
#: GeCO success at K_max 10 by the served τ: benchmarks/metaworld/INVESTIGATION.md (τ = 2, 4,
#: 8; 50 episodes/task, same weights) and RESULTS.md Table 1 (τ* = 16). Another τ has no figure.
GECO_SUCCESS = {2.0: 0.978, 4.0: 0.976, 8.0: 0.972, 16.0: 0.962}


@dataclass(frozen=True)
class PerCall:
    """One variant, one call at a time: latency, mean field evaluations per call, and its
    Meta-World success where a figure exists (``None``: left out of the JSON)."""

    latency: LatencySummary
    mean_field_evals: float
    success_metaworld: float | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {**self.latency.to_json(), "mean_field_evals": self.mean_field_evals}
        if self.success_metaworld is not None:
            out["success_metaworld"] = self.success_metaworld
        return out


@dataclass(frozen=True)
class Batched:
    """One call over every recorded observation: its batch, Σ NFE, the sampling rows the
    network evaluated (RF: no OOD proxy) and its wall time."""

    batch: int
    sum_nfe: int
    rows_evaluated: int
    ms: float

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class AdaptiveSection:
    """Section 4: the recorded observations, the served τ and K_max, GeCO's success at that τ
    (``None``: no figure) and the RF variant matched to it, per call and batched."""

    observations: int
    tasks: list[str]
    k_max: int
    tolerance: float
    geco_success: float | None
    matched_rf: str
    per_call: dict[str, PerCall]
    batched: dict[str, Batched]

    def to_json(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["per_call"] = {k: v.to_json() for k, v in self.per_call.items()}
        out["batched"] = {k: v.to_json() for k, v in self.batched.items()}
        return out


def matched_rf(geco_success: float | None) -> str:
    """The RF variant to beat: its fewest steps whose success is at least GeCO's (or, if none
    reaches it, RF's best), so GeCO is timed against an RF that plans as well as it does."""
    steps = max(RF_SUCCESS, key=lambda n: (RF_SUCCESS[n], -n))
    if geco_success is not None:
        steps = min((n for n, s in RF_SUCCESS.items() if s >= geco_success), default=steps)
    return f"rf_{steps}"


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
            out = policy.infer([PolicyRequest(obs, seed=seed * 1000 + t * 100 + c)])[0]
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
            return policy.infer([PolicyRequest(obs, seed=seed, tolerance=tolerance)])[0].nfe

        return run

    def rf_served(n: int) -> Callable[[dict, int], int]:
        def run(obs: dict, seed: int) -> int:
            rf.infer([PolicyRequest(obs, max_steps=n, seed=seed)])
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


def _batched(policy: GeCOPolicy, rf: GeCOPolicy, obs: list[dict]) -> dict[str, Batched]:
    """One call over every recorded observation: rows the network evaluated vs Σ NFE."""
    out: dict[str, Batched] = {}
    runs: list[tuple[str, GeCOPolicy, float | None, int | None]] = [
        ("geco_early_exit", policy, None, None),
        ("geco_forced_kmax", policy, 0.0, None),
        *((f"rf_{n}", rf, None, n) for n in RF_STEPS),
    ]  # name, policy, tolerance, max_steps (None: the checkpoint's)
    for name, who, tolerance, max_steps in runs:
        before = who.rows_evaluated
        started = time.perf_counter()
        outputs = who.infer(
            [
                PolicyRequest(o, seed=i, tolerance=tolerance, max_steps=max_steps)
                for i, o in enumerate(obs)
            ]
        )
        ms = (time.perf_counter() - started) * 1e3
        out[name] = Batched(
            batch=len(obs),
            sum_nfe=int(sum(o.nfe for o in outputs)),
            rows_evaluated=int(who.rows_evaluated - before),  # sampling rows (RF: no proxy)
            ms=round(ms, 2),
        )
    return out


def measure(profile: Profile, policy: GeCOPolicy) -> AdaptiveSection:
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
    tolerance = float(policy.cfg.sampler.tolerance)  # the checkpoint's served τ
    geco_success = GECO_SUCCESS.get(tolerance) if policy.cfg.sampler.max_steps == 10 else None
    success: dict[str, float | None] = {"geco_early_exit": geco_success}
    success |= {f"rf_{n}": s for n, s in RF_SUCCESS.items()}
    per_call = {
        n: PerCall(summarize(ms[n]), round(float(np.mean(nfe[n])), 2), success.get(n))
        for n in names
    }
    return AdaptiveSection(
        observations=len(obs),
        tasks=list(MT10)[: profile.tasks],
        k_max=policy.cfg.sampler.max_steps,
        tolerance=tolerance,
        geco_success=geco_success,
        matched_rf=matched_rf(geco_success),
        per_call=per_call,
        batched=_batched(policy, rf, obs),
    )
