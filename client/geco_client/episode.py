"""The episode-level OOD test: a one-sided CUSUM over the planning calls of an episode.

A stateless server scores each call; the robot holds the episode. Per call the served
``ood_score`` is standardised with the statistics of in-distribution calls of the same **call
kind** (``CALL_KINDS``: an episode's first call, a cold replan, a warm start, a warm start that
holds a committed prefix; their scores differ in scale) and, for a prompt the model knows, of
that prompt (tasks differ in their typical score)::

    z_j = (g(score_j) − μ_kind) / σ_kind        g = identity or log
    S_j = max(0, S_{j−1} + z_j − k)             S_{−1} = 0
    fire at the first j with S_j > h

A call of a kind the model has no statistics for adds no evidence (S_j = S_{j−1}): it is not
judged by another kind's statistics. k (the drift) is the evidence per call a familiar episode
may carry; h is calibrated on in-distribution episodes (``calibrate``) so that the false-alarm
rate per episode stays within ``budget`` with the stated confidence. The parameters travel in
the model's metadata (``ood.episode``), so ``OODWatchdog`` needs none.

Pure Python and NumPy: the robot side runs it without torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "CALL_KINDS",
    "Alarm",
    "Call",
    "EpisodeDetector",
    "EpisodeTest",
    "calibrate",
    "call_kind",
    "first_alarm",
    "peak",
    "upper_bound",
]

Stats = tuple[float, float]  # (μ, σ)

#: The kinds of planning call, as they go on the wire: an episode's first call (cold), a cold
#: replan after it, a warm start with no held prefix (``inference_delay`` 0), a warm start
#: holding a committed prefix (``inference_delay`` d > 0).
CALL_KINDS = ("first", "cold", "warm", "warm_prefix")
#: How a checkpoint written before call kinds named its two statistics.
_OLD_KINDS = {"cold": "first", "warm": "warm"}


def call_kind(
    first: bool,
    warm_started: bool | None,
    prev_actions: bool = False,
    inference_delay: int = 0,
) -> str:
    """The kind of one call, from what the robot sent and got back.

    ``first``: the episode's first call; ``warm_started``: the reply's field (None when the
    reply has none: then whether ``prev_actions`` were sent decides); ``inference_delay``: the
    d the call was sent with. A call the server did not warm-start is cold whatever was sent."""
    warm = prev_actions if warm_started is None else warm_started
    if not warm:
        return "first" if first else "cold"
    return "warm_prefix" if inference_delay > 0 else "warm"


def _check_kind(kind: str, where: str) -> str:
    if kind not in CALL_KINDS:
        raise ValueError(f"{where}: unknown call kind {kind!r}; kinds are {', '.join(CALL_KINDS)}")
    return kind


@dataclass(frozen=True)
class EpisodeTest:
    """The calibrated parameters (a checkpoint's ``ood.episode``)."""

    threshold: float  # h
    drift: float = 1.0  # k
    transform: str = "identity"  # g: "identity" or "log"
    kinds: Mapping[str, Stats] = field(default_factory=dict)  # call kind → (μ, σ), all prompts
    prompts: Mapping[str, Mapping[str, Stats]] = field(default_factory=dict)  # prompt → kind →
    budget: float = 0.05  # the per-episode false-alarm rate it was calibrated to
    calibration: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.transform not in ("log", "identity"):
            raise ValueError(f"transform must be log or identity, got {self.transform!r}")
        stats = [(k, k, s) for k, s in self.kinds.items()]
        stats += [
            (f"{p!r} {k}", k, s) for p, kinds in self.prompts.items() for k, s in kinds.items()
        ]
        for name, kind, (_, std) in stats:
            _check_kind(kind, name)
            if not std > 0:
                raise ValueError(f"the {name} standard deviation must be > 0, got {std}")
        if self.drift < 0 or not 0.0 < self.budget < 1.0:
            raise ValueError("drift must be ≥ 0 and budget in (0, 1)")

    @property
    def calibrated_kinds(self) -> tuple[str, ...]:
        """The call kinds this test has statistics for, in ``CALL_KINDS`` order."""
        return tuple(k for k in CALL_KINDS if k in self.kinds)

    @classmethod
    def from_wire(cls, spec: Mapping[str, Any]) -> EpisodeTest:
        """From the metadata map (``ood.episode``) or a checkpoint's config. A map without
        ``kinds`` is the format before call kinds: its ``cold`` statistics were fitted on
        episodes' first calls (``first``), its ``warm`` ones on warm calls (``warm``)."""
        if "kinds" in spec:
            kinds = {str(k): _stats(s) for k, s in dict(spec["kinds"]).items()}
            rename: Mapping[str, str] | None = None
        else:
            kinds = {new: _stats(spec[old]) for old, new in _OLD_KINDS.items() if old in spec}
            rename = _OLD_KINDS
        prompts = {
            str(p): {
                (rename.get(str(k), str(k)) if rename else str(k)): _stats(s)
                for k, s in dict(by_kind).items()
            }
            for p, by_kind in dict(spec.get("prompts") or {}).items()
        }
        return cls(
            threshold=float(spec["threshold"]),
            drift=float(spec["drift"]),
            transform=str(spec.get("transform", "identity")),
            kinds=kinds,
            prompts=prompts,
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
            "kinds": {k: pair(s) for k, s in self.kinds.items()},
            "prompts": {
                p: {k: pair(s) for k, s in kinds.items()} for p, kinds in self.prompts.items()
            },
            "budget": self.budget,
            "calibration": dict(self.calibration),
        }

    def stats(self, kind: str, prompt: str | None = None) -> Stats | None:
        """(μ, σ) of ``kind``: the prompt's own where the model knows the prompt and has them,
        else the all-prompt ones; None when the model has no calibration for ``kind``."""
        _check_kind(kind, "standardise")
        own = self.prompts.get(prompt.strip()) if prompt is not None else None
        return (own or {}).get(kind) or self.kinds.get(kind)

    def standardise(self, score: float, kind: str, prompt: str | None = None) -> float | None:
        """z of one call, or None for a kind without a calibration (it carries no evidence)."""
        stats = self.stats(kind, prompt)
        if stats is None:
            return None
        mean, std = stats
        return (_transform(score, self.transform) - mean) / std


def _stats(spec: Mapping[str, Any]) -> Stats:
    return float(spec["mean"]), float(spec["std"])


@dataclass(frozen=True)
class Call:
    """One planning call as the detector sees it."""

    score: float  # the reply's ood_score
    kind: str = "first"  # its call kind (``call_kind``)
    prompt: str | None = None  # the instruction the robot sent

    def __post_init__(self) -> None:
        _check_kind(self.kind, "Call")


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

    def update(self, score: float, kind: str, prompt: str | None = None) -> bool:
        """Add one call; True once the test has fired (it stays fired until ``reset``). A
        call of a kind the test has no statistics for leaves S as it was."""
        z = self.test.standardise(score, kind, prompt)
        if z is not None:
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
        z = test.standardise(c.score, c.kind, c.prompt)
        if z is not None:
            level = max(0.0, level + z - test.drift)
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


def _fit(values: Sequence[float], least: int = 2) -> Stats | None:
    if len(values) < max(least, 2):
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
    min_prompt_calls: int = 10,
    groups: Sequence[str] | None = None,
) -> EpisodeTest:
    """Fit the test on in-distribution episodes.

    (μ, σ) of g(score) per call kind over all calls (a kind with fewer than 2 calls stays
    uncalibrated), and per known prompt and kind with at least ``min_prompt_calls`` calls when
    ``per_prompt``; then h: the lowest episode peak such that the Clopper–Pearson upper bound
    (at ``confidence``) on the rate of episodes peaking above it is within ``budget`` — a
    margin for the tail the calibration set did not see, so held-out episodes keep the budget.
    The episodes may mix loops (cold, warm, real-time replanning): with ``groups`` (each
    episode's loop) h is the largest of the groups' own thresholds, so the bound holds for each
    loop on its own, not only for the mix."""
    if not 0.0 < budget < 1.0 or not 0.0 < confidence < 1.0:
        raise ValueError(f"budget and confidence must lie in (0, 1), got {budget}, {confidence}")
    if len(episodes) < 2:
        raise ValueError(f"calibration needs at least 2 episodes, got {len(episodes)}")
    labels = ["all"] * len(episodes) if groups is None else [str(g) for g in groups]
    if len(labels) != len(episodes):
        raise ValueError(f"groups: {len(labels)} labels for {len(episodes)} episodes")

    def values(kind: str, prompt: str | None = None) -> list[float]:
        return [
            _transform(c.score, transform)
            for e in episodes
            for c in e
            if c.kind == kind and (prompt is None or c.prompt == prompt)
        ]

    kinds = {k: s for k in CALL_KINDS if (s := _fit(values(k))) is not None}
    prompts: dict[str, dict[str, Stats]] = {}
    if per_prompt:
        for prompt in sorted({c.prompt for e in episodes for c in e if c.prompt is not None}):
            fitted = {
                k: s for k in kinds if (s := _fit(values(k, prompt), min_prompt_calls)) is not None
            }
            if fitted:
                prompts[prompt] = fitted
    unfitted = EpisodeTest(math.inf, drift, transform, kinds, prompts)
    peaks = [peak(e, unfitted) for e in episodes]
    by_group = {g: [p for p, lg in zip(peaks, labels, strict=True) if lg == g] for g in labels}
    threshold = max(_budget_threshold(p, budget, confidence) for p in by_group.values())
    provenance: dict[str, Any] = {
        "episodes": len(peaks),
        "alarms": sum(p > threshold for p in peaks),
        "confidence": confidence,
    }
    if groups is not None:
        for g, p in by_group.items():
            provenance[f"episodes_{g}"] = len(p)
            provenance[f"alarms_{g}"] = sum(v > threshold for v in p)
    provenance.update(calibration or {})
    return EpisodeTest(threshold, drift, transform, kinds, prompts, budget, provenance)


def _budget_threshold(peaks: Sequence[float], budget: float, confidence: float) -> float:
    """The lowest peak h such that the upper bound on the rate of episodes peaking above it
    is within ``budget`` (the bound grows with the alarm count: the largest count within it)."""
    ordered = sorted(peaks, reverse=True)
    n, allowed = len(ordered), 0
    while allowed + 1 < n and upper_bound(allowed + 1, n, confidence) <= budget:
        allowed += 1
    return max(ordered[allowed], 1e-6)  # exactly ``allowed`` episodes peak above it (no ties)
