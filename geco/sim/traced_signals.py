"""Per-call OOD signals read from traced rollouts, and the fits built on them.

A traced warm rollout (``Chunking(mode="warm")``, ``trace=True``, a cold probe row of P ≥ 3
steps at τ = 0 beside every warm call) records, per call, the residual norms of the row that
produced the actions and of its probe. Every candidate score is a function of those traces —
a shorter probe is a prefix of a longer one — so one rollout scores every design:

- ``contrast`` (served): ``z(log r_late) − z(log r_early)``; a cold call (the episode's first)
  reads r_early = r₂ and r_late = its final residual from its own trace, a warm call r_early =
  its probe's r₂ and r_late = ‖f‖ at the warm iterate (``geco.ood.contrast_score``);
- ``norm``: GeCO's served norm score (cold: the final residual; warm: ‖f‖ at the warm iterate);
- ``nfe``: the evaluations the action row used;
- ``early``: −r₂ (the early residual alone, sign-flipped: familiar conditions pull harder).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geco.config import ContrastScore
from geco.ood import contrast_score, early_residual, fit_contrast
from geco.sim.envs import PROMPTS
from geco.sim.rollout import EpisodeResult
from geco.sim.shifts import MISMATCH, SCENE_TASK
from geco_client import episode as episodic

EARLY_STEP = 2  # r₂: the strongest early residual (benchmarks/metaworld/OOD.md)
SIGNALS = ("contrast", "norm", "nfe", "early")


@dataclass(frozen=True)
class CallTrace:
    warm: bool
    early: float  # r_early (cold: own trace; warm: probe)
    late: float  # r_late (cold: final; warm: at the warm iterate)
    nfe: int
    prompt: str  # the instruction the robot sent


def prompt_sent(e: EpisodeResult) -> str:
    if e.shift == "scene":
        return PROMPTS[SCENE_TASK[e.task]]
    return PROMPTS[MISMATCH[e.task]] if e.shift == "instruction" else PROMPTS[e.task]


def call_traces(e: EpisodeResult, early_step: int = EARLY_STEP) -> list[CallTrace]:
    if e.residuals is None:
        raise ValueError(f"{e.task} {e.seed}: the rollout was not traced")
    probes = e.probe_residuals or [[] for _ in e.residuals]
    out = []
    prompt = prompt_sent(e)
    for j, (r, p, n) in enumerate(zip(e.residuals, probes, e.nfe, strict=True)):
        warm = j > 0 and bool(p)
        if warm:
            out.append(CallTrace(True, early_residual(p, early_step), r[0], n, prompt))
        else:
            out.append(CallTrace(False, early_residual(r, early_step), r[-1], n, prompt))
    return out


@dataclass(frozen=True)
class Contrasts:
    cold: ContrastScore
    warm: ContrastScore

    def score(self, c: CallTrace) -> float:
        return contrast_score(c.early, c.late, self.warm if c.warm else self.cold)


def fit_contrasts(episodes: Sequence[EpisodeResult], early_step: int = EARLY_STEP) -> Contrasts:
    calls = [c for e in episodes for c in call_traces(e, early_step)]
    fits = {}
    for warm in (False, True):
        mine = [c for c in calls if c.warm is warm]
        fits[warm] = fit_contrast([c.early for c in mine], [c.late for c in mine], early_step)
    return Contrasts(cold=fits[False], warm=fits[True])


def signal(name: str, c: CallTrace, contrasts: Contrasts) -> float:
    """One per-call score, larger = less familiar."""
    if name == "contrast":
        return contrasts.score(c)
    if name == "norm":
        return c.late
    if name == "nfe":
        return float(c.nfe)
    if name == "early":
        return -c.early
    raise ValueError(f"unknown signal {name!r}")


def episode_calls(
    e: EpisodeResult, name: str, contrasts: Contrasts, early_step: int = EARLY_STEP
) -> list[episodic.Call]:
    """The episode as the detector sees it; these rollouts hold no prefix (d = 0), so a call is
    ``warm``, or cold: the episode's ``first`` or a ``cold`` replan."""
    return [
        episodic.Call(
            signal(name, c, contrasts),
            "warm" if c.warm else "first" if j == 0 else "cold",
            c.prompt,
        )
        for j, c in enumerate(call_traces(e, early_step))
    ]


def call_thresholds(
    episodes: Sequence[EpisodeResult], name: str, contrasts: Contrasts, quantile: float
) -> tuple[float, float]:
    """Per-call thresholds (cold, warm) at the in-distribution ``quantile``."""
    calls = [c for e in episodes for c in call_traces(e)]
    out = []
    for warm in (False, True):
        values = [signal(name, c, contrasts) for c in calls if c.warm is warm]
        out.append(float(np.quantile(values, quantile)))
    return out[0], out[1]
