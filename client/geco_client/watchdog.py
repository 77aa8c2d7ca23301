"""``OODWatchdog``: stop an episode when it leaves the policy's distribution.

Two rules over the planning calls of an episode:

- ``mode="episode"`` (the default when the model serves one): the model's calibrated
  episode-level test (``geco_client.episode``, parameters from the server's metadata,
  ``ood.episode``): a CUSUM over the calls' ``ood_score``, calibrated so that at most its budget
  (5 % by default) of in-distribution episodes are ever stopped;
- ``mode="call"``: the paper's early reporting (§4.3) — the first call the server flags
  (``ood``), or whose ``ood_score`` exceeds ``score_threshold`` when one is given. Its
  false-alarm rate is per call (``ood.call_false_alarm_rate``, 10 % by default), so over an
  episode of many calls it stops many good episodes: keep it for dashboards and experiments.

In episode mode each call is judged with the statistics of its own call kind
(``geco_client.episode.call_kind``: the episode's first call, a cold replan, a warm start, a
warm start holding a prefix), read from what was sent (``prev_actions``, ``inference_delay``)
and the reply's ``warm_started``. A kind the model has no calibration for adds no evidence: the
watchdog logs a warning the first time it sees one (naming the kind and the kinds the model
has), and does not stop episodes on statistics fitted to another kind. Each reply gains
``call_kind``.

``stop`` records the call (0-based, in this episode), its control step (``call × replan_steps``
unless the loop that runs the episode knows better), the score, its call kind and, in episode
mode, the test statistic at the alarm.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from geco_client.episode import EpisodeDetector, EpisodeTest, call_kind
from geco_client.policy import BasePolicy

__all__ = ["OODStop", "OODWatchdog"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OODStop:
    call: int  # the index of the call at which the episode was stopped
    score: float  # its ood_score
    threshold: float | None  # call mode: the client-side threshold (None: the server's flag)
    step: int | None = None  # the control step of that call
    statistic: float | None = None  # episode mode: the test statistic S at the alarm
    mode: str = "call"  # "episode" or "call"
    kind: str | None = None  # the call kind of that call (``geco_client.episode.CALL_KINDS``)


class OODWatchdog(BasePolicy):
    """Wraps a chunk policy (put it inside an ``ActionChunkBroker`` to watch planning calls).

    Each reply gains ``ood_stop`` (whether the episode should stop); ``stop`` holds the alarm
    until ``reset()``. With no arguments it runs the model's episode test, or, for a model
    without one, follows the server's per-call flag. ``score_threshold`` implies the per-call
    rule on ``ood_score``; ``test`` supplies an episode test of the caller's own."""

    def __init__(
        self,
        policy: BasePolicy,
        score_threshold: float | None = None,
        mode: str | None = None,
        test: EpisodeTest | None = None,
        replan_steps: int | None = None,
    ) -> None:
        if mode not in (None, "episode", "call"):
            raise ValueError(f"mode must be 'episode' or 'call', got {mode!r}")
        if mode == "episode" and score_threshold is not None:
            raise ValueError("score_threshold belongs to the per-call rule (mode='call')")
        self.policy = policy
        self.score_threshold = score_threshold
        self._mode = "call" if score_threshold is not None else mode
        self._test = test
        self._replan_steps = replan_steps
        self._prompt_key: str | None = None
        self._detector: EpisodeDetector | None = None
        self._resolved = False
        self._model = ""
        self.calls = 0
        self.stop: OODStop | None = None
        #: Call kinds seen without a calibration (each was warned about once).
        self.uncalibrated: set[str] = set()

    @property
    def should_stop(self) -> bool:
        return self.stop is not None

    @property
    def mode(self) -> str:
        """The rule in force ("episode" or "call"), from the server's metadata if need be."""
        self._resolve()
        return str(self._mode)

    @property
    def test(self) -> EpisodeTest | None:
        self._resolve()
        return self._test

    def _resolve(self) -> None:
        if self._resolved:
            return
        meta = self.policy.get_server_metadata()
        self._model = str(meta.get("model", ""))
        self._prompt_key = next(
            (f["key"] for f in meta.get("observation_spec", ()) if f.get("kind") == "prompt"),
            None,
        )
        if self._replan_steps is None:
            self._replan_steps = int(meta.get("action_spec", {}).get("steps_per_call", 0)) or None
        if self._mode != "call" and self._test is None:
            spec = (meta.get("ood") or {}).get("episode")
            self._test = EpisodeTest.from_wire(spec) if spec else None
            if self._test is None and self._mode == "episode":
                raise ValueError(
                    f"model {meta.get('model')!r} serves no episode-level OOD test "
                    "(ood.episode in its metadata); use mode='call'"
                )
        if self._mode is None:
            self._mode = "episode" if self._test is not None else "call"
        if self._mode == "episode" and self._test is not None:
            self._detector = EpisodeDetector(self._test)
        self._resolved = True

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        self._resolve()
        reply = self.policy.infer(obs)
        score = float(reply["ood_score"])
        warm = reply.get("warm_started")
        kind = call_kind(
            self.calls == 0,
            None if warm is None else bool(warm),
            obs.get("prev_actions") is not None,
            int(obs.get("inference_delay") or 0),
        )
        statistic: float | None = None
        if self._detector is not None:
            prompt = obs.get(self._prompt_key) if self._prompt_key else None
            if isinstance(prompt, bytes):
                prompt = prompt.decode("utf-8", "replace")
            if kind not in self._detector.test.kinds:
                self._warn_uncalibrated(kind)
            flagged = self._detector.update(
                score, kind, prompt if isinstance(prompt, str) else None
            )
            statistic = self._detector.statistic
        elif self.score_threshold is None:
            flagged = bool(reply["ood"])
        else:
            flagged = score > self.score_threshold
        if flagged and self.stop is None:
            step = self.calls * self._replan_steps if self._replan_steps else None
            self.stop = OODStop(
                self.calls, score, self.score_threshold, step, statistic, str(self._mode), kind
            )
        self.calls += 1
        reply["ood_stop"] = self.stop is not None
        reply["call_kind"] = kind
        return reply

    def _warn_uncalibrated(self, kind: str) -> None:
        if kind in self.uncalibrated:
            return
        self.uncalibrated.add(kind)
        assert self._test is not None
        log.warning(
            "OODWatchdog: model %r has no episode-test calibration for %r calls (it has: %s); "
            "these calls add no evidence, so the OOD stop does not watch them. Replan as the "
            "model was calibrated, or recalibrate it for %r calls.",
            self._model,
            kind,
            ", ".join(self._test.calibrated_kinds) or "none",
            kind,
        )

    def reset(self) -> None:
        self.calls, self.stop = 0, None
        if self._detector is not None:
            self._detector.reset()
        self.policy.reset()

    def get_server_metadata(self) -> dict[str, Any]:
        return self.policy.get_server_metadata()

    def close(self) -> None:
        self.policy.close()
