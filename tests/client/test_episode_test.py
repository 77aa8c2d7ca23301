"""The episode-level OOD test (``geco_client.episode``) and ``OODWatchdog``'s two rules.

Calibration is checked on synthetic score sequences with known statistics: in-distribution
calls are i.i.d. N(μ, σ) per start kind, so held-out episodes drawn the same way must be
stopped at about the budget (never far above it), and a mean shift of the OOD kind must be
caught. The watchdog wraps a scripted reply source (the thing under test is the watchdog's
bookkeeping, not a policy); ``tests/client/test_robot.py`` runs it against a real server.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from geco_client import BasePolicy, OODWatchdog
from geco_client.episode import (
    Call,
    EpisodeDetector,
    EpisodeTest,
    calibrate,
    first_alarm,
    peak,
    upper_bound,
)

pytestmark = pytest.mark.timeout(60)


def _episodes(
    rng: np.random.Generator, n: int, calls: int, shift: float = 0.0, prompt: str = "p"
) -> list[list[Call]]:
    """Cold first call N(5, 2), then warm calls N(−1, 0.5) (+ shift in units of σ)."""
    out = []
    for _ in range(n):
        cold = Call(float(rng.normal(5.0 + 2.0 * shift, 2.0)), False, prompt)
        warm = [
            Call(float(rng.normal(-1.0 + 0.5 * shift, 0.5)), True, prompt) for _ in range(calls - 1)
        ]
        out.append([cold, *warm])
    return out


def test_calibration_keeps_the_budget_on_held_out_episodes() -> None:
    rng = np.random.default_rng(1)
    test = calibrate(_episodes(rng, 400, 20), budget=0.05, drift=0.5, confidence=0.9)
    assert test.cold == pytest.approx((5.0, 2.0), rel=0.1)
    assert test.warm == pytest.approx((-1.0, 0.5), rel=0.1)
    held_out = _episodes(rng, 2000, 20)
    rate = float(np.mean([first_alarm(e, test) is not None for e in held_out]))
    # Within budget (the bound holds with 90 % confidence; this seed's calibration is one draw,
    # the held-out rate's own standard error is 0.5 %), yet not a test that never fires.
    assert 0.005 < rate <= 0.05 + 0.01
    shifted = _episodes(rng, 400, 20, shift=1.5)
    assert np.mean([first_alarm(e, test) is not None for e in shifted]) > 0.95


def test_calibration_counts_alarms_by_the_upper_bound() -> None:
    rng = np.random.default_rng(1)
    episodes = _episodes(rng, 200, 10)
    test = calibrate(episodes, budget=0.05, confidence=0.9)
    alarms = sum(peak(e, test) > test.threshold for e in episodes)
    assert alarms == test.calibration["alarms"]
    assert upper_bound(alarms, 200, 0.9) <= 0.05 < upper_bound(alarms + 1, 200, 0.9)
    # A looser confidence allows more calibration alarms, hence a lower threshold.
    assert calibrate(episodes, budget=0.05, confidence=0.5).threshold < test.threshold


def test_upper_bound_matches_known_values() -> None:
    # Clopper–Pearson one-sided 95 %: 0 of 59 → 0.05 (the "rule of three" region), 3 of 100.
    assert upper_bound(0, 59, 0.95) == pytest.approx(1 - 0.05 ** (1 / 59), abs=1e-6)
    assert upper_bound(3, 100, 0.95) == pytest.approx(0.07571, abs=1e-4)  # Beta(4, 97) quantile
    assert upper_bound(10, 10, 0.9) == 1.0


def test_per_prompt_statistics_separate_tasks_with_different_levels() -> None:
    rng = np.random.default_rng(2)
    a = _episodes(rng, 150, 12, prompt="a")
    b = _episodes(rng, 150, 12, shift=1.0, prompt="b")  # task b runs higher, in distribution
    test = calibrate(a + b, budget=0.05)
    assert set(test.prompts) == {"a", "b"}
    assert test.prompts["b"]["warm"][0] > test.prompts["a"]["warm"][0]
    # An unknown prompt takes the all-prompt statistics.
    assert test.standardise(1.0, True, "never seen") == pytest.approx(
        (1.0 - test.warm[0]) / test.warm[1]
    )
    # Scenes of task a under prompt b's statistics look familiar, under a's they are shifted.
    shifted_a = _episodes(rng, 300, 12, shift=1.0, prompt="a")
    assert np.mean([first_alarm(e, test) is not None for e in shifted_a]) > 0.5


def test_detector_fires_once_at_the_first_crossing_and_resets() -> None:
    test = EpisodeTest(threshold=2.0, drift=0.5, cold=(0.0, 1.0), warm=(0.0, 1.0))
    detector = EpisodeDetector(test)
    scores = [0.0, 1.0, 1.5, 1.0, 3.0, -5.0]  # S: 0, 0.5, 1.5, 2.0, 4.5, 0
    fired = [detector.update(s, warm=True) for s in scores]
    assert fired == [False, False, False, False, True, True]  # S = 2.0 is not above h
    assert detector.alarm is not None and detector.alarm.call == 4
    assert detector.alarm.statistic == pytest.approx(4.5)
    assert detector.statistic == 0.0  # the statistic goes on; the alarm stays
    detector.reset()
    assert detector.alarm is None and detector.calls == 0 and not detector.update(0.0)


def test_wire_round_trip_and_validation() -> None:
    test = calibrate(_episodes(np.random.default_rng(3), 50, 5), budget=0.1)
    assert EpisodeTest.from_wire(test.wire()) == test
    with pytest.raises(ValueError, match="standard deviation"):
        EpisodeTest(threshold=1.0, warm=(0.0, 0.0))
    with pytest.raises(ValueError, match="budget"):
        calibrate(_episodes(np.random.default_rng(3), 5, 5), budget=1.5)
    with pytest.raises(ValueError, match="transform"):
        EpisodeTest(threshold=1.0, transform="sqrt")
    assert EpisodeTest(threshold=1.0, transform="log").standardise(math.e, False) == 1.0


class Replies(BasePolicy):
    """Answers call j with ``scores[j]``; the first call cold, the rest warm."""

    def __init__(self, scores: list[float], flags: list[bool], episode: dict[str, Any] | None):
        self.scores, self.flags, self.episode = scores, flags, episode
        self.calls = 0
        self.resets = 0

    def get_server_metadata(self) -> dict[str, Any]:
        ood: dict[str, Any] = {"detector": "score", "episode": self.episode}
        return {
            "model": "scripted",
            "observation_spec": [{"key": "prompt", "kind": "prompt"}],
            "action_spec": {"steps_per_call": 8},
            "ood": ood,
        }

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        j = self.calls
        self.calls += 1
        return {
            "ood_score": self.scores[j],
            "ood": self.flags[j],
            "warm_started": j > 0,
        }

    def reset(self) -> None:
        self.calls = 0
        self.resets += 1


EPISODE = EpisodeTest(
    threshold=2.0, drift=0.5, cold=(0.0, 1.0), warm=(0.0, 1.0), prompts={"p": {"warm": (1.0, 1.0)}}
).wire()


def test_watchdog_runs_the_served_episode_test_by_default() -> None:
    source = Replies([0.0, 2.0, 2.5, 3.0, 0.0], [False, True, False, True, False], EPISODE)
    watchdog = OODWatchdog(source)
    assert watchdog.mode == "episode" and watchdog.test is not None
    # Prompt p's warm calls are standardised with μ = 1: z = 1.0, 1.5, 2.0 → S = 0.5, 1.5, 3.0.
    stops = [watchdog.infer({"prompt": "p"})["ood_stop"] for _ in range(5)]
    assert stops == [False, False, False, True, True]  # the per-call flag at call 1 is ignored
    stop = watchdog.stop
    assert stop is not None and (stop.call, stop.step, stop.mode) == (3, 24, "episode")
    assert stop.statistic == pytest.approx(3.0) and stop.score == 3.0
    watchdog.reset()
    assert watchdog.stop is None and watchdog.calls == 0 and source.resets == 1


def test_watchdog_call_rule_and_fallback() -> None:
    flags = [False, True, False, True]
    called = OODWatchdog(Replies([0.0, 9.0, 0.0, 9.0], flags, EPISODE), mode="call")
    assert [called.infer({"prompt": "p"})["ood_stop"] for _ in range(4)] == [
        False,
        True,
        True,
        True,
    ]
    assert called.stop is not None and (called.stop.call, called.stop.mode) == (1, "call")
    # A model without an episode test: the default follows the server's flag; asking for the
    # episode rule is refused with a message that names the model.
    assert OODWatchdog(Replies([0.0], [False], None)).mode == "call"
    with pytest.raises(ValueError, match="scripted"):
        OODWatchdog(Replies([0.0], [False], None), mode="episode").infer({})
    threshold = OODWatchdog(Replies([1.0, 5.0], [False, False], EPISODE), score_threshold=4.0)
    assert [threshold.infer({})["ood_stop"] for _ in range(2)] == [False, True]
    assert threshold.mode == "call" and threshold.stop is not None
    assert threshold.stop.threshold == 4.0
