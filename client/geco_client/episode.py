"""The episode-level OOD test: a one-sided CUSUM over the planning calls of an episode.

A stateless server scores each call; the robot holds the episode. Per call the served
``ood_score`` is standardised with the statistics of in-distribution calls of the same start
kind (an episode's first call is cold, the rest warm-started, and the two differ in scale) and,
for a prompt the model knows, of that prompt (tasks differ in their typical score)::

    z_j = (g(score_j) − μ) / σ                  g = identity or log
    S_j = max(0, S_{j−1} + z_j − k)             S_{−1} = 0
    fire at the first j with S_j > h

k (the drift) is the evidence per call a familiar episode may carry; h is calibrated on
in-distribution episodes (``calibrate``) so that the false-alarm rate per episode stays within
``budget`` with the stated confidence. The parameters travel in the model's metadata
(``ood.episode``), so ``OODWatchdog`` needs none.

Pure Python and NumPy: the robot side runs it without torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "Alarm",
    "Call",
    "EpisodeDetector",
    "EpisodeTest",
    "calibrate",
    "first_alarm",
    "peak",
    "upper_bound",
]

Stats = tuple[float, float]  # (μ, σ)


@dataclass(frozen=True)
class EpisodeTest:
    """The calibrated parameters (a checkpoint's ``ood.episode``)."""

    threshold: float  # h
    drift: float = 1.0  # k
    transform: str = "identity"  # g: "identity" or "log"
    cold: Stats = (0.0, 1.0)  # of g(score) on cold calls, all prompts
    warm: Stats = (0.0, 1.0)  # on warm-started calls, all prompts
    prompts: Mapping[str, Mapping[str, Stats]] = field(default_factory=dict)  # prompt → kind →
    budget: float = 0.05  # the per-episode false-alarm rate it was calibrated to
    calibration: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.transform not in ("log", "identity"):
            raise ValueError(f"transform must be log or identity, got {self.transform!r}")
        stats = [("cold", self.cold), ("warm", self.warm)]
        stats += [(f"{p!r} {k}", s) for p, kinds in self.prompts.items() for k, s in kinds.items()]
        for name, (_, std) in stats:
            if not std > 0:
                raise ValueError(f"the {name} standard deviation must be > 0, got {std}")
        if self.drift < 0 or not 0.0 < self.budget < 1.0:
            raise ValueError("drift must be ≥ 0 and budget in (0, 1)")

    @classmethod
    def from_wire(cls, spec: Mapping[str, Any]) -> EpisodeTest:
        """From the metadata map (``ood.episode``) or a checkpoint's config."""
        return cls(
            threshold=float(spec["threshold"]),
            drift=float(spec["drift"]),
            transform=str(spec.get("transform", "identity")),
            cold=_stats(spec["cold"]),
            warm=_stats(spec["warm"]),
            prompts={
                str(p): {str(k): _stats(s) for k, s in kinds.items()}
                for p, kinds in dict(spec.get("prompts") or {}).items()
            },
            budget=float(spec.get("budget", 0.05)),
            calibration=dict(spec.get("calibration") or {}),
        )

    def wire(self) -> dict[str, Any]:
        def pair(s: Stats) -> dict[str, float]:
            return {"mean": s[0], "std": s[1]}

        return {
            "kind": "cusum",
            "threshold": self.threshold,
            "drift": self.drift,
            "transform": self.transform,
            "cold": pair(self.cold),
            "warm": pair(self.warm),
            "prompts": {
                p: {k: pair(s) for k, s in kinds.items()} for p, kinds in self.prompts.items()
            },
            "budget": self.budget,
            "calibration": dict(self.calibration),
        }

    def standardise(self, score: float, warm: bool, prompt: str | None = None) -> float:
        kind = "warm" if warm else "cold"
        own = self.prompts.get(prompt.strip()) if prompt is not None else None
        mean, std = (own or {}).get(kind) or (self.warm if warm else self.cold)
        return (_transform(score, self.transform) - mean) / std


def _stats(spec: Mapping[str, Any]) -> Stats:
    return float(spec["mean"]), float(spec["std"])


@dataclass(frozen=True)
class Call:
    """One planning call as the detector sees it."""

    score: float  # the reply's ood_score
    warm: bool = False  # the reply's warm_started
    prompt: str | None = None  # the instruction the robot sent


@dataclass(frozen=True)
class Alarm:
    call: int  # the index of the call at which the test fired (0-based, in the episode)
    statistic: float  # S at that call


class EpisodeDetector:
    """The running test of one episode: ``update`` per call, ``reset`` between episodes."""

    def __init__(self, test: EpisodeTest) -> None:
        self.test = test
        self.statistic = 0.0
        self.calls = 0
        self.alarm: Alarm | None = None

    def update(self, score: float, warm: bool = False, prompt: str | None = None) -> bool:
        """Add one call; True once the test has fired (it stays fired until ``reset``)."""
        z = self.test.standardise(score, warm, prompt)
        self.statistic = max(0.0, self.statistic + z - self.test.drift)
        if self.alarm is None and self.statistic > self.test.threshold:
            self.alarm = Alarm(self.calls, self.statistic)
        self.calls += 1
        return self.alarm is not None

    def reset(self) -> None:
        self.statistic, self.calls, self.alarm = 0.0, 0, None


def _transform(score: float, kind: str) -> float:
    if kind == "identity":
        return float(score)
    return math.log(max(float(score), 1e-12))


def path(calls: Sequence[Call], test: EpisodeTest) -> list[float]:
    """S_j over an episode's calls."""
    level, out = 0.0, []
    for c in calls:
        level = max(0.0, level + test.standardise(c.score, c.warm, c.prompt) - test.drift)
        out.append(level)
    return out


def first_alarm(calls: Sequence[Call], test: EpisodeTest) -> int | None:
    """The index of the call at which the test fires, or None."""
    return next((j for j, s in enumerate(path(calls, test)) if s > test.threshold), None)


def peak(calls: Sequence[Call], test: EpisodeTest) -> float:
    """max_j S_j: the episode fires exactly when its peak exceeds h."""
    return max(path(calls, test), default=0.0)


def upper_bound(alarms: int, episodes: int, confidence: float) -> float:
    """The one-sided Clopper–Pearson upper confidence bound on a rate seen as alarms/episodes."""
    if alarms >= episodes:
        return 1.0
    lo, hi = alarms / episodes, 1.0
    for _ in range(60):  # bisection on P(Bin(n, u) ≤ m) = 1 − confidence
        mid = (lo + hi) / 2
        if _binomial_cdf(alarms, episodes, mid) > 1.0 - confidence:
            lo = mid
        else:
            hi = mid
    return hi


def _binomial_cdf(m: int, n: int, p: float) -> float:
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0 if m < n else 1.0
    log_p, log_q = math.log(p), math.log1p(-p)
    terms = [
        math.lgamma(n + 1)
        - math.lgamma(k + 1)
        - math.lgamma(n - k + 1)
        + k * log_p
        + (n - k) * log_q
        for k in range(m + 1)
    ]
    top = max(terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in terms))


def _fit(values: Sequence[float]) -> Stats | None:
    if len(values) < 2:
        return None
    return float(np.mean(values)), max(float(np.std(values)), 1e-6)


def calibrate(
    episodes: Sequence[Sequence[Call]],
    budget: float = 0.05,
    drift: float = 1.0,
    transform: str = "identity",
    confidence: float = 0.9,
    per_prompt: bool = True,
    calibration: Mapping[str, Any] | None = None,
) -> EpisodeTest:
    """Fit the test on in-distribution episodes.

    (μ, σ) of g(score) per start kind over all calls, and per known prompt when ``per_prompt``;
    then h: the lowest episode peak such that the Clopper–Pearson upper bound (at
    ``confidence``) on the rate of episodes peaking above it is within ``budget`` — a margin
    for the tail the calibration set did not see, so held-out episodes keep the budget."""
    if not 0.0 < budget < 1.0 or not 0.0 < confidence < 1.0:
        raise ValueError(f"budget and confidence must lie in (0, 1), got {budget}, {confidence}")
    if len(episodes) < 2:
        raise ValueError(f"calibration needs at least 2 episodes, got {len(episodes)}")

    def values(warm: bool, prompt: str | None = None) -> list[float]:
        return [
            _transform(c.score, transform)
            for e in episodes
            for c in e
            if c.warm is warm and (prompt is None or c.prompt == prompt)
        ]

    cold, warm = _fit(values(False)) or (0.0, 1.0), _fit(values(True)) or (0.0, 1.0)
    prompts: dict[str, dict[str, Stats]] = {}
    if per_prompt:
        for prompt in sorted({c.prompt for e in episodes for c in e if c.prompt is not None}):
            kinds = {"cold": _fit(values(False, prompt)), "warm": _fit(values(True, prompt))}
            fitted = {k: s for k, s in kinds.items() if s is not None}
            if fitted:
                prompts[prompt] = fitted
    unfitted = EpisodeTest(math.inf, drift, transform, cold, warm, prompts)
    peaks = sorted((peak(e, unfitted) for e in episodes), reverse=True)
    n = len(peaks)
    allowed = 0  # the upper bound grows with the alarm count: the largest count within budget
    while allowed + 1 < n and upper_bound(allowed + 1, n, confidence) <= budget:
        allowed += 1
    threshold = max(peaks[allowed], 1e-6)  # exactly ``allowed`` episodes peak above it (no ties)
    provenance = {
        "episodes": n,
        "alarms": sum(p > threshold for p in peaks),
        "confidence": confidence,
        **(calibration or {}),
    }
    return EpisodeTest(threshold, drift, transform, cold, warm, prompts, budget, provenance)
