import itertools

import numpy as np
import pytest

from geco.config import LeakyBucketFilter, MovingAverageFilter, OODConfig
from geco.ood import (
    auroc,
    calibrate,
    is_ood,
    leaky_bucket_peak,
    moving_average_final,
    ood_signals,
)


def test_moving_average_smooths_the_last_window():
    assert moving_average_final([9, 1, 2, 3, 4, 5], window=5) == pytest.approx(3.0)
    assert moving_average_final([2.0, 4.0], window=5) == pytest.approx(3.0)
    with pytest.raises(ValueError):
        moving_average_final([], window=5)


def test_leaky_bucket_accumulates_sustained_excess_only():
    # Without leak the bucket sums (r − τ)+; one spike fills less than a sustained excess.
    assert leaky_bucket_peak([0.6, 0.6, 0.6], tau=0.5, leak=0.0) == pytest.approx(0.3)
    assert leaky_bucket_peak([0.1, 2.0, 0.1], tau=0.5, leak=0.0) == pytest.approx(1.5)
    # With leak it drains between spikes: b = max(0, (1 − λ)·b + (r − τ)+).
    assert leaky_bucket_peak([1.5, 0.0, 0.0, 1.5], tau=0.5, leak=0.5) == pytest.approx(1.125)
    assert leaky_bucket_peak([0.1, 0.2], tau=0.5, leak=0.0) == 0.0


def test_uncalibrated_config_never_flags():
    signals = ood_signals([100.0, 50.0], OODConfig())
    for detector in ("score", "moving_average", "leaky_bucket"):
        assert not is_ood(signals, OODConfig(detector=detector))


def test_detectors_use_their_own_thresholds():
    cfg = OODConfig(
        score_threshold=1.0,
        moving_average=MovingAverageFilter(window=2, threshold=2.0),
        leaky_bucket=LeakyBucketFilter(tau=1.0, leak=0.0, capacity=3.0),
    )
    signals = ood_signals([4.0, 1.5], cfg)  # score 1.5, MA 2.75, bucket 3.0 + 0.5
    assert is_ood(signals, cfg.model_copy(update={"detector": "score"}))
    assert is_ood(signals, cfg.model_copy(update={"detector": "moving_average"}))
    assert is_ood(signals, cfg.model_copy(update={"detector": "leaky_bucket"}))
    calm = ood_signals([1.0, 0.5], cfg)
    for detector in ("score", "moving_average", "leaky_bucket"):
        assert not is_ood(calm, cfg.model_copy(update={"detector": detector}))


def test_calibration_keeps_the_requested_fraction_of_in_distribution_calls():
    rng = np.random.default_rng(0)
    calls = [list(rng.uniform(0.0, 5.0, size=rng.integers(1, 12))) for _ in range(400)]
    cfg = calibrate(calls, OODConfig(), quantile=0.9)
    for detector in ("score", "moving_average", "leaky_bucket"):
        det = cfg.model_copy(update={"detector": detector})
        flagged = np.mean([is_ood(ood_signals(r, det), det) for r in calls])
        assert 0.05 <= flagged <= 0.12, (detector, flagged)
    assert cfg.calibration["calls"] == 400
    with pytest.raises(ValueError, match="quantile"):
        calibrate(calls, OODConfig(), quantile=1.5)


def test_auroc_matches_pairwise_counting():
    rng = np.random.default_rng(1)
    neg = rng.normal(0, 1, 40).round(1)  # rounding makes ties
    pos = rng.normal(1, 1, 30).round(1)
    pairs = list(itertools.product(neg, pos))
    expected = np.mean([1.0 if p > n else 0.5 if p == n else 0.0 for n, p in pairs])
    assert auroc(neg, pos) == pytest.approx(expected)
    assert auroc([0, 1], [2, 3]) == 1.0
    assert auroc([2, 3], [0, 1]) == 0.0
