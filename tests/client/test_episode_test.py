"""The episode-level OOD test (``geco_client.episode``) and ``OODWatchdog``'s two rules.

Calibration is checked on synthetic score sequences with known statistics: in-distribution
calls are i.i.d. N(μ, σ) per call kind, so held-out episodes drawn the same way must be
stopped at about the budget (never far above it), whichever loop (cold, warm or real-time
replanning) made them, and a mean shift of the OOD kind must be caught. The watchdog wraps a
scripted reply source (the thing under test is the watchdog's bookkeeping, not a policy);
``tests/client/test_robot.py`` runs it against a real server.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pytest

from geco_client import BasePolicy, OODWatchdog
from geco_client.episode import (
    CALL_KINDS,
    Call,
    EpisodeDetector,
    EpisodeTest,
    calibrate,
    call_kind,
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
        cold = Call(float(rng.normal(5.0 + 2.0 * shift, 2.0)), "first", prompt)
        warm = [
            Call(float(rng.normal(-1.0 + 0.5 * shift, 0.5)), "warm", prompt)
            for _ in range(calls - 1)
        ]
        out.append([cold, *warm])
    return out


def test_calibration_keeps_the_budget_on_held_out_episodes() -> None:
    rng = np.random.default_rng(1)
    test = calibrate(_episodes(rng, 400, 20), budget=0.05, drift=0.5, confidence=0.9)
    assert test.kinds["first"] == pytest.approx((5.0, 2.0), rel=0.1)
    assert test.kinds["warm"] == pytest.approx((-1.0, 0.5), rel=0.1)
    assert test.calibrated_kinds == ("first", "warm")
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
    mean, std = test.kinds["warm"]
    assert test.standardise(1.0, "warm", "never seen") == pytest.approx((1.0 - mean) / std)
    # Scenes of task a under prompt b's statistics look familiar, under a's they are shifted.
    shifted_a = _episodes(rng, 300, 12, shift=1.0, prompt="a")
    assert np.mean([first_alarm(e, test) is not None for e in shifted_a]) > 0.5


def test_detector_fires_once_at_the_first_crossing_and_resets() -> None:
    test = EpisodeTest(threshold=2.0, drift=0.5, kinds={"first": (0.0, 1.0), "warm": (0.0, 1.0)})
    detector = EpisodeDetector(test)
    scores = [0.0, 1.0, 1.5, 1.0, 3.0, -5.0]  # S: 0, 0.5, 1.5, 2.0, 4.5, 0
    fired = [detector.update(s, "warm") for s in scores]
    assert fired == [False, False, False, False, True, True]  # S = 2.0 is not above h
    assert detector.alarm is not None and detector.alarm.call == 4
    assert detector.alarm.statistic == pytest.approx(4.5)
    assert detector.statistic == 0.0  # the statistic goes on; the alarm stays
    detector.reset()
    assert detector.alarm is None and detector.calls == 0 and not detector.update(0.0, "first")


def test_wire_round_trip_and_validation() -> None:
    test = calibrate(_episodes(np.random.default_rng(3), 50, 5), budget=0.1)
    assert EpisodeTest.from_wire(test.wire()) == test
    with pytest.raises(ValueError, match="standard deviation"):
        EpisodeTest(threshold=1.0, kinds={"warm": (0.0, 0.0)})
    with pytest.raises(ValueError, match="budget"):
        calibrate(_episodes(np.random.default_rng(3), 5, 5), budget=1.5)
    with pytest.raises(ValueError, match="transform"):
        EpisodeTest(threshold=1.0, transform="sqrt")
    with pytest.raises(ValueError, match="unknown call kind 'hot'"):
        EpisodeTest(threshold=1.0, kinds={"hot": (0.0, 1.0)})
    with pytest.raises(ValueError, match="first, cold, warm, warm_prefix"):
        Call(1.0, "replan")
    logged = EpisodeTest(threshold=1.0, transform="log", kinds={"first": (0.0, 1.0)})
    assert logged.standardise(math.e, "first") == 1.0


class Replies(BasePolicy):
    """Answers call j with ``scores[j]``; warm-started where ``warm`` says (default: every call
    but the first)."""

    def __init__(
        self,
        scores: list[float],
        flags: list[bool],
        episode: dict[str, Any] | None,
        warm: list[bool] | None = None,
    ):
        self.scores, self.flags, self.episode = scores, flags, episode
        self.warm = warm if warm is not None else [j > 0 for j in range(len(scores))]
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
            "warm_started": self.warm[j],
        }

    def reset(self) -> None:
        self.calls = 0
        self.resets += 1


EPISODE = EpisodeTest(
    threshold=2.0,
    drift=0.5,
    kinds={"first": (0.0, 1.0), "warm": (0.0, 1.0)},
    prompts={"p": {"warm": (1.0, 1.0)}},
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


# --- call kinds -------------------------------------------------------------------------------


def test_call_kind_from_what_was_sent_and_the_reply() -> None:
    assert call_kind(True, False) == "first"
    assert call_kind(False, False) == "cold"
    assert call_kind(False, True, prev_actions=True) == "warm"
    assert call_kind(False, True, prev_actions=True, inference_delay=2) == "warm_prefix"
    # The reply decides: prev_actions the server did not warm-start from make a cold call, and
    # a server that warm-starts a session by itself makes a warm one.
    assert call_kind(False, False, prev_actions=True, inference_delay=2) == "cold"
    assert call_kind(False, True) == "warm"
    # A reply without warm_started: what was sent decides.
    assert call_kind(False, None, prev_actions=True) == "warm"
    assert call_kind(True, None) == "first"
    assert CALL_KINDS == ("first", "cold", "warm", "warm_prefix")


def test_reads_the_format_before_call_kinds() -> None:
    old = {
        "kind": "cusum",
        "threshold": 4.0,
        "drift": 0.5,
        "transform": "identity",
        "cold": {"mean": 0.1, "std": 1.3},
        "warm": {"mean": 0.2, "std": 1.2},
        "prompts": {"open the door": {"cold": {"mean": 0.5, "std": 0.8}}},
        "budget": 0.05,
        "calibration": {"episodes": 300},
    }
    test = EpisodeTest.from_wire(old)
    assert test.kinds == {"first": (0.1, 1.3), "warm": (0.2, 1.2)}
    assert test.prompts == {"open the door": {"first": (0.5, 0.8)}}
    assert test.calibrated_kinds == ("first", "warm")  # cold replans and prefixes: not calibrated
    assert test.standardise(1.0, "cold") is None and test.standardise(1.0, "warm_prefix") is None
    assert test.standardise(1.3, "first", "open the door") == pytest.approx(1.0)
    # Written back, it is the new format, read the same.
    assert "kinds" in test.wire() and EpisodeTest.from_wire(test.wire()) == test


def test_the_checkpoint_config_reads_the_format_before_call_kinds() -> None:
    from geco.config import EpisodeTestConfig

    old = {
        "threshold": 4.0,
        "drift": 1.0,
        "cold": {"mean": 0.1, "std": 1.3},
        "warm": {"mean": 0.2, "std": 1.2},
        "prompts": {"p": {"cold": {"mean": 0.5, "std": 0.8}, "warm": {"mean": 0.0, "std": 1.0}}},
    }
    cfg = EpisodeTestConfig.model_validate(old)
    assert set(cfg.kinds) == {"first", "warm"} and set(cfg.prompts["p"]) == {"first", "warm"}
    dumped = cfg.model_dump(mode="json")
    assert EpisodeTest.from_wire(dumped) == EpisodeTest.from_wire(old)
    with pytest.raises(ValueError, match="kinds"):
        EpisodeTestConfig.model_validate({"threshold": 4.0, "kinds": {"hot": old["cold"]}})


def _loop_episodes(
    rng: np.random.Generator, n: int, loop: str, calls: int = 20, shift: float = 0.0
) -> list[list[Call]]:
    """Episodes of one replanning loop; every kind has its own scale (μ, σ), shifted by
    ``shift`` σ for an out-of-distribution episode."""
    scale = {
        "first": (5.0, 2.0),
        "cold": (2.0, 1.0),
        "warm": (-1.0, 0.5),
        "warm_prefix": (0.5, 0.2),
    }
    later = {"cold": "cold", "warm": "warm", "real_time": "warm_prefix"}[loop]
    out = []
    for _ in range(n):
        kinds = ["first"] + [later] * (calls - 1)
        out.append(
            [
                Call(float(rng.normal(scale[k][0] + shift * scale[k][1], scale[k][1])), k, "p")
                for k in kinds
            ]
        )
    return out


def test_per_kind_calibration_keeps_its_budget_on_held_out_sequences_of_every_kind() -> None:
    rng = np.random.default_rng(4)
    loops = ("cold", "warm", "real_time")
    mix = [e for loop in loops for e in _loop_episodes(rng, 150, loop)]
    test = calibrate(mix, budget=0.05, drift=0.5, confidence=0.9)
    assert test.calibrated_kinds == CALL_KINDS
    assert test.kinds["cold"] == pytest.approx((2.0, 1.0), rel=0.1)
    assert test.kinds["warm_prefix"] == pytest.approx((0.5, 0.2), rel=0.1)
    for loop in loops:  # held out: other draws of each loop on its own
        held_out = _loop_episodes(rng, 1500, loop)
        rate = float(np.mean([first_alarm(e, test) is not None for e in held_out]))
        assert 0.005 < rate <= 0.05 + 0.015, (loop, rate)
        shifted = _loop_episodes(rng, 300, loop, shift=1.5)
        assert np.mean([first_alarm(e, test) is not None for e in shifted]) > 0.95, loop
    # What the per-kind statistics fix: cold replans judged as the first call's kind (the two
    # statistics of the format before call kinds) stop most good cold-replanning episodes.
    two = calibrate(
        [[Call(c.score, "first" if c.kind == "cold" else c.kind, c.prompt) for c in e] for e in mix]
    )
    held_out = _loop_episodes(rng, 600, "cold")
    as_first = [[Call(c.score, "first", c.prompt) for c in e] for e in held_out]
    assert np.mean([first_alarm(e, two) is not None for e in as_first]) < 0.2  # fitted that way
    warm_only = calibrate([e for e in mix if e[1].kind == "warm"], drift=0.5)
    assert np.mean([first_alarm(e, warm_only) is not None for e in held_out]) == 0.0  # no cold


def test_watchdog_judges_each_call_by_its_kind() -> None:
    episode = EpisodeTest(
        threshold=2.0,
        drift=0.5,
        kinds={
            "first": (0.0, 1.0),
            "cold": (10.0, 1.0),
            "warm": (0.0, 1.0),
            "warm_prefix": (5.0, 1.0),
        },
    ).wire()
    # A cold replan scoring 10 is typical of its kind (z = 0); a held-prefix call scoring 5 too.
    source = Replies([0.0, 10.0, 5.0, 10.0], [False] * 4, episode, warm=[False, False, True, False])
    watchdog = OODWatchdog(source)
    sent = [{}, {}, {"prev_actions": np.zeros((8, 4)), "inference_delay": 2}, {}]
    replies = [watchdog.infer({"prompt": "p", **extra}) for extra in sent]
    assert [r["call_kind"] for r in replies] == ["first", "cold", "warm_prefix", "cold"]
    assert not any(r["ood_stop"] for r in replies) and watchdog.uncalibrated == set()


def test_watchdog_warns_once_on_a_kind_without_calibration_and_adds_no_evidence(
    caplog: pytest.LogCaptureFixture,
) -> None:
    scores = [0.0, 9.0, 9.0, 9.0, 9.0]  # z = 9 each, were cold replans judged as first calls
    with caplog.at_level(logging.WARNING, logger="geco_client.watchdog"):
        watchdog = OODWatchdog(Replies(scores, [True] * 5, EPISODE, warm=[False] * 5))
        replies = [watchdog.infer({"prompt": "p"}) for _ in scores]
    assert [r["call_kind"] for r in replies] == ["first", "cold", "cold", "cold", "cold"]
    assert not any(r["ood_stop"] for r in replies) and watchdog.stop is None
    assert watchdog.uncalibrated == {"cold"}
    warned = [r for r in caplog.records if r.name == "geco_client.watchdog"]
    assert len(warned) == 1
    message = warned[0].getMessage()
    assert "'cold'" in message and "first, warm" in message and "'scripted'" in message
    # A later episode warns no more; the calibrated kinds still carry evidence.
    watchdog.reset()
    source = watchdog.policy
    assert isinstance(source, Replies)
    source.scores, source.warm = [0.0, 5.0, 5.0], [False, True, True]
    with caplog.at_level(logging.WARNING, logger="geco_client.watchdog"):
        assert [watchdog.infer({"prompt": "q"})["ood_stop"] for _ in range(3)] == [
            False,
            True,
            True,
        ]
    assert len([r for r in caplog.records if r.name == "geco_client.watchdog"]) == 1
    assert watchdog.stop is not None and watchdog.stop.kind == "warm"
