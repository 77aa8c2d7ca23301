"""OOD signals from the optimisation dynamics (paper §3.4, §4.3), their calibration and the
metrics that judge a detector (AUROC, Time Saved).

Within one planning call the loop yields residual norms ``r_k = ‖f(a_k, s)‖₂``. The raw score is
the final one. Two online filters over ``r_k`` resist single noisy steps:

- moving average: ``r̃_k = mean(r_{k−w+1} … r_k)``, read at the call's last step, flag when
  ``r̃_K > τ_ma`` — the final score smoothed over the last w steps. (Deliberate: every call
  starts from noise, so ``r̃_k`` over the first steps is large for any input and "at any step"
  would only see that transient.) A call shorter than w steps averages the steps it has.
- leaky bucket: ``b_k = max(0, (1−λ)·b_{k−1} + (r_k − τ)₊)``; flag when ``max_k b_k ≥ B``.

Thresholds are calibrated on held-out in-distribution calls: each is set at a quantile q of the
in-distribution statistic, so a fraction ≈ q of in-distribution calls stays unflagged (the
paper's "TPR ≈ 90 %" operating point for q = 0.9).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geco.config import (
    ContrastScore,
    LeakyBucketFilter,
    MovingAverageFilter,
    OODConfig,
    Standardisation,
    replace,
)


def moving_average_final(residuals: Sequence[float], window: int) -> float:
    """The mean of the last w residual norms (all of them if there are fewer)."""
    if len(residuals) == 0:
        raise ValueError("no residual norms")
    return float(np.mean(np.asarray(residuals[-window:], dtype=np.float64)))


def leaky_bucket_peak(residuals: Sequence[float], tau: float, leak: float) -> float:
    """max over k of the bucket level ``b_k`` (starting from ``b_{−1} = 0``): the paper's
    "flag if b_k ≥ B at any step". With λ = 0 the bucket never drains, so B must be
    calibrated above the in-distribution start-up transient (``calibrate`` does)."""
    level = peak = 0.0
    for r in residuals:
        level = max(0.0, (1.0 - leak) * level + max(r - tau, 0.0))
        peak = max(peak, level)
    return peak


@dataclass(frozen=True)
class OODSignals:
    score: float  # the raw final field norm
    moving_average: float  # the smoothed final residual
    leaky_bucket: float  # peak bucket level


def early_residual(trace: Sequence[float], step: int) -> float:
    """r_step of a trace, or its last residual when the descent stopped sooner."""
    if len(trace) == 0:
        raise ValueError("no residual norms")
    return float(trace[min(step, len(trace) - 1)])


def contrast_score(early: float, late: float, c: ContrastScore) -> float:
    """``z(log r_late) − z(log r_early)``, each standardised on in-distribution calls."""
    return _z(late, c.late) - _z(early, c.early)


def _z(r: float, s: Standardisation) -> float:
    return (math.log(max(r, 1e-12)) - s.mean) / s.std


def fit_contrast(early: Sequence[float], late: Sequence[float], step: int) -> ContrastScore:
    """The contrast's standardisations from in-distribution calls' (r_early, r_late)."""
    if len(early) < 2 or len(early) != len(late):
        raise ValueError("the contrast needs at least 2 in-distribution calls, paired")
    return ContrastScore(early_step=step, early=_fit(early), late=_fit(late))


def _fit(values: Sequence[float]) -> Standardisation:
    logs = np.log(np.maximum(np.asarray(values, dtype=np.float64), 1e-12))
    return Standardisation(mean=float(logs.mean()), std=max(float(logs.std()), 1e-6))


def ood_signals(
    residuals: Sequence[float], cfg: OODConfig, score: float | None = None
) -> OODSignals:
    """The signals of one call's trace; ``score`` replaces the final norm (the contrast)."""
    return OODSignals(
        score=float(residuals[-1]) if score is None else float(score),
        moving_average=moving_average_final(residuals, cfg.moving_average.window),
        leaky_bucket=leaky_bucket_peak(residuals, cfg.leaky_bucket.tau, cfg.leaky_bucket.leak),
    )


def is_ood(signals: OODSignals, cfg: OODConfig) -> bool:
    """The served flag, by the configured detector; False while it is uncalibrated."""
    if cfg.detector == "score":
        return cfg.score_threshold is not None and signals.score > cfg.score_threshold
    if cfg.detector == "moving_average":
        threshold = cfg.moving_average.threshold
        return threshold is not None and signals.moving_average > threshold
    capacity = cfg.leaky_bucket.capacity
    return capacity is not None and signals.leaky_bucket >= capacity


def calibrate(
    residuals: Sequence[Sequence[float]], cfg: OODConfig, quantile: float = 0.9
) -> OODConfig:
    """Thresholds from in-distribution calls' residual norms, at the given quantile.

    The raw threshold τ_OOD and τ_ma are quantiles of the raw score and the smoothed final residual.
    The bucket keeps its λ; its fill level τ is set to τ_OOD (what counts as a large residual)
    and its capacity B to the quantile of the in-distribution peak level (at least a tiny
    positive number, so an empty bucket never flags).
    """
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must lie in (0, 1), got {quantile}")
    if len(residuals) < 2:
        raise ValueError(
            f"calibration needs at least 2 in-distribution calls, got {len(residuals)}"
        )
    scores = np.array([r[-1] for r in residuals])
    score_threshold = float(np.quantile(scores, quantile))
    window = cfg.moving_average.window
    ma = np.array([moving_average_final(r, window) for r in residuals])
    leak = cfg.leaky_bucket.leak
    buckets = np.array([leaky_bucket_peak(r, score_threshold, leak) for r in residuals])
    capacity = max(float(np.quantile(buckets, quantile)), 1e-6)
    return replace(
        cfg,
        score_threshold=score_threshold,
        moving_average=MovingAverageFilter(
            window=window, threshold=float(np.quantile(ma, quantile))
        ),
        leaky_bucket=LeakyBucketFilter(tau=score_threshold, leak=leak, capacity=capacity),
        calibration={"quantile": quantile, "calls": len(residuals)},
    )


def auroc(negatives: Sequence[float], positives: Sequence[float]) -> float:
    """Area under the ROC curve with positives (OOD) expected to score higher; ties count ½."""
    neg = np.asarray(negatives, dtype=np.float64)
    pos = np.asarray(positives, dtype=np.float64)
    if neg.size == 0 or pos.size == 0:
        raise ValueError("AUROC needs both negatives and positives")
    combined = np.concatenate([neg, pos])
    order = combined.argsort(kind="mergesort")
    ranks = np.empty(combined.size)
    sorted_values = combined[order]
    # Average ranks over ties (1-based), the Mann-Whitney U statistic.
    _, first, counts = np.unique(sorted_values, return_index=True, return_counts=True)
    average = first + (counts + 1) / 2.0
    ranks[order] = np.repeat(average, counts)
    u = ranks[neg.size :].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u / (neg.size * pos.size))


def time_saved(first_call: int | None, steps_per_call: int, episode_steps: int) -> float:
    """The paper's Time Saved of one OOD episode stopped at planning call ``first_call``
    (0-based): ``1 − t_report / T_total``, 0 when it was never stopped."""
    return 0.0 if first_call is None else 1.0 - first_call * steps_per_call / episode_steps
