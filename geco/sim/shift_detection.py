"""OOD detection over several kinds of shift, per call and per episode (``geco ood``).

Splits (documented in ``benchmarks/metaworld/OOD.md``):

- **calibration**: MT10 under their own instructions, ``calibration_episodes`` fresh layouts per
  task from ``CALIBRATION_SEED`` on — layouts no table reports. They fit the contrast's
  standardisations, the per-call thresholds and the episode test;
- **ID test**: MT10, ``episodes`` layouts per task from ``seed`` on (the Table 1 layouts);
- **shifts** (``geco.sim.shifts``): ``task`` and ``scene`` (the held-out tasks' scenes under
  their own or an MT10 instruction, ``ood_episodes`` each), ``layout``, ``sensor`` and
  ``instruction`` (MT10 scenes, ``shift_episodes`` per task each).

Every episode runs as a robot runs the served model by default: warm-started replanning
(``Chunking(mode="warm")``), with a cold probe row traced beside each warm call, so the served
score and every alternative are computed from the same calls (``geco.sim.traced_signals``).
Per call: AUROC of each signal, ID test calls against each shift's calls. Per episode: the
fraction of ID test episodes each detector stops, of each shift's episodes, the Time Saved
(``1 − t_stop / T_total`` averaged over the shift's episodes, 0 when never stopped) and the
calls to detection. The rectified-flow baseline's flow-matching-loss score comes from its own
cold rollouts of the same episodes. ``geco.sim.served_calibration`` serves what it calibrated.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from geco.config import ContrastScore
from geco.ood import auroc, time_saved
from geco.sim import traced_signals as sig
from geco.sim.evaluate import EvalPool, run_episodes
from geco.sim.planner import PlannerSpec, make_planner
from geco.sim.rollout import Chunking, EpisodeResult, EvalSettings, episode_specs
from geco.sim.shifts import HELD_OUT_SHIFTS, SHIFTS
from geco_client import episode as episodic

CALIBRATION_SEED = 700_000  # calibration layouts: EVAL_SEED_BASE + 700000 on (no table uses them)
SHIFT_SEED = 100_000  # the MT10 shifts' layouts, apart from the ID test's


@dataclass(frozen=True)
class ShiftSettings:
    id_tasks: tuple[str, ...]
    ood_tasks: tuple[str, ...]
    shifts: tuple[str, ...] = ("task", "layout", "sensor", "instruction")
    calibration_episodes: int = 30  # per ID task
    episodes: int = 20  # ID test episodes per task
    ood_episodes: int = 20  # per held-out task (task shift)
    shift_episodes: int = 10  # per MT10 task, for each MT10 shift
    budget: float = 0.05  # per-episode false-alarm budget
    confidence: float = 0.9  # of the budget's upper bound (episodic.calibrate)
    drift: float = 0.5  # CUSUM k
    quantile: float = 0.9  # per-call thresholds: the ID calibration quantile
    probe_steps: int = 8  # the traced probe (≥ early step + 1; the served probe is a prefix)
    episode_steps: int = 200
    seed: int = 0
    batch: int = 32
    workers: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        unknown = [s for s in self.shifts if s not in SHIFTS or s == "none"]
        if unknown or not self.shifts:
            raise ValueError(f"unknown shifts {unknown}; choose from {', '.join(SHIFTS[1:])}")
        if self.probe_steps < sig.EARLY_STEP + 1:
            raise ValueError(f"probe_steps must be ≥ {sig.EARLY_STEP + 1}")

    @classmethod
    def from_json(cls, settings: dict[str, Any]) -> ShiftSettings:
        """The settings a report's ``to_json`` wrote (lists read back as tuples)."""
        values: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()
        }
        return cls(**values)


def quick_settings(**changes: Any) -> ShiftSettings:
    """The smoke run (``--quick``): every shift kind on 2 MT10 and 2 held-out tasks, 2–3
    episodes per group of 40 steps; ``changes`` override any field."""
    sizes: dict[str, Any] = {
        "id_tasks": ("reach-v3", "push-v3"),
        "ood_tasks": ("faucet-open-v3", "hammer-v3"),
        "calibration_episodes": 3,
        "episodes": 2,
        "ood_episodes": 2,
        "shift_episodes": 2,
        "episode_steps": 40,
    }
    return ShiftSettings(**{**sizes, **changes})


@dataclass(frozen=True)
class EpisodeStops:
    """One detector on one group of episodes."""

    stopped: float  # fraction of the episodes it stopped
    time_saved: float  # mean over the episodes (0 for one never stopped)
    calls_to_detection: float | None  # mean over the stopped ones (1 = the first call)
    episodes: int


@dataclass(frozen=True)
class ServedCalibration:
    """What the calibration episodes fitted, as served: the contrast's standardisations and
    per-call thresholds, cold and warm, and the episode test (its wire form)."""

    contrast_cold: ContrastScore
    contrast_warm: ContrastScore
    cold_threshold: float
    warm_threshold: float
    episode: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {
            "contrast_cold": self.contrast_cold.model_dump(),
            "contrast_warm": self.contrast_warm.model_dump(),
            "thresholds": {"cold": self.cold_threshold, "warm": self.warm_threshold},
            "episode": self.episode,
        }

    @classmethod
    def from_json(cls, served: dict[str, Any]) -> ServedCalibration:
        return cls(
            contrast_cold=ContrastScore(**served["contrast_cold"]),
            contrast_warm=ContrastScore(**served["contrast_warm"]),
            cold_threshold=served["thresholds"]["cold"],
            warm_threshold=served["thresholds"]["warm"],
            episode=served["episode"],
        )


@dataclass(frozen=True)
class BaselineReport:
    """The rectified-flow policy's flow-matching-loss score on the same episodes."""

    per_call_auroc: dict[str, float]  # per shift
    success: dict[str, float]  # per group


@dataclass(frozen=True)
class ShiftReport:
    """What ``run_shift_detection`` measured; ``to_json`` is its ``ood-shifts.json``."""

    settings: ShiftSettings
    success: dict[str, float]  # per group, warm as served
    nfe: dict[str, float]  # mean per call, per group
    per_call_auroc: dict[str, dict[str, float]]  # signal -> shift -> AUROC
    per_episode: dict[str, dict[str, EpisodeStops]]  # detector -> group -> stops
    call_false_alarm_rate: dict[str, float]  # the per-call flag on ID test calls, cold / warm
    served: ServedCalibration
    baseline: BaselineReport | None = None

    def to_json(self) -> dict[str, Any]:
        s = self.settings
        out: dict[str, Any] = {
            "settings": {
                **asdict(s),
                "id_tasks": list(s.id_tasks),
                "ood_tasks": list(s.ood_tasks),
                "shifts": list(s.shifts),
            },
            "success": self.success,
            "nfe": self.nfe,
            "per_call_auroc": self.per_call_auroc,
            "per_episode": {
                name: {g: asdict(stops) for g, stops in groups.items()}
                for name, groups in self.per_episode.items()
            },
            "call_false_alarm_rate": self.call_false_alarm_rate,
            "served": self.served.to_json(),
        }
        if self.baseline is not None:
            out["baseline"] = asdict(self.baseline)
        return out


def _specs(s: ShiftSettings) -> dict[str, list[Any]]:
    groups: dict[str, list[Any]] = {
        "calibration": episode_specs(s.id_tasks, s.calibration_episodes, CALIBRATION_SEED),
        "none": episode_specs(s.id_tasks, s.episodes, s.seed),
    }
    for shift in s.shifts:
        if shift in HELD_OUT_SHIFTS:
            groups[shift] = episode_specs(s.ood_tasks, s.ood_episodes, s.seed, shift=shift)
        else:
            seed = s.seed + SHIFT_SEED
            groups[shift] = episode_specs(s.id_tasks, s.shift_episodes, seed, shift=shift)
    return groups


def _run(
    spec: PlannerSpec,
    groups: dict[str, list[Any]],
    s: ShiftSettings,
    chunking: Chunking,
    pool: EvalPool | None,
    desc: str,
) -> dict[str, list[EpisodeResult]]:
    flat = [x for g in groups.values() for x in g]
    settings = EvalSettings(
        tasks=s.id_tasks + s.ood_tasks,
        episodes=1,
        seed=s.seed,
        episode_steps=s.episode_steps,
        batch=s.batch,
        workers=s.workers,
        trace=True,
        progress=s.progress,
        chunking=chunking,
    )
    results, _ = run_episodes(spec, flat, settings, desc, pool=pool)
    out, at = {}, 0
    for name, g in groups.items():
        out[name] = results[at : at + len(g)]
        at += len(g)
    return out


def _per_episode(
    runs: dict[str, list[EpisodeResult]],
    stop: Callable[[EpisodeResult], int | None],
    steps_per_call: int,
    s: ShiftSettings,
) -> dict[str, EpisodeStops]:
    """Stopped fraction, Time Saved and calls to detection of one detector, per group."""
    out: dict[str, EpisodeStops] = {}
    for name, group in runs.items():
        if name == "calibration":
            continue
        stops = [stop(e) for e in group]
        hit = [j for j in stops if j is not None]
        saved = [time_saved(j, steps_per_call, s.episode_steps) for j in stops]
        out[name] = EpisodeStops(
            stopped=round(float(np.mean([j is not None for j in stops])), 4),
            time_saved=round(float(np.mean(saved)), 4),
            calls_to_detection=round(float(np.mean(hit)) + 1.0, 2) if hit else None,
            episodes=len(group),
        )
    return out


def run_shift_detection(
    geco: PlannerSpec,
    baseline: PlannerSpec | None,
    s: ShiftSettings,
    pool: EvalPool | None = None,
) -> ShiftReport:
    """The whole benchmark; ``report.served`` is the calibration to serve."""
    info = make_planner(geco).info
    if info.objective != "geco":
        raise ValueError(f"{geco.target}: the OOD policy must be a GeCO checkpoint")
    groups = _specs(s)
    probe = {"ood_score": "probe", "probe": {"max_steps": s.probe_steps, "tolerance": 0.0}}
    spec = PlannerSpec(geco.target, sampler=json.dumps({"warm_start": probe}))
    runs = _run(spec, groups, s, Chunking(mode="warm"), pool, "ood shifts")
    cal = runs["calibration"]
    contrasts = sig.fit_contrasts(cal)
    shifts = [g for g in runs if g not in ("calibration", "none")]

    # Per call: AUROC of each signal, ID test calls vs each shift's calls.
    per_call: dict[str, dict[str, float]] = {}
    for name in sig.SIGNALS:
        ids = [c.score for e in runs["none"] for c in sig.episode_calls(e, name, contrasts)]
        per_call[name] = {
            shift: round(
                auroc(
                    ids,
                    [c.score for e in runs[shift] for c in sig.episode_calls(e, name, contrasts)],
                ),
                4,
            )
            for shift in shifts
        }
    success = {g: round(float(np.mean([e.success for e in runs[g]])), 4) for g in runs}
    nfe = {g: round(float(np.mean([n for e in runs[g] for n in e.nfe])), 3) for g in runs}

    # Detectors, calibrated on the calibration episodes only.
    detectors: dict[str, dict[str, EpisodeStops]] = {}
    tests: dict[str, episodic.EpisodeTest] = {}
    thresholds: dict[str, tuple[float, float]] = {}  # per signal: per-call (cold, warm)
    for name, transform in (("contrast", "identity"), ("norm", "log")):
        cal_calls = [sig.episode_calls(e, name, contrasts) for e in cal]
        test = episodic.calibrate(
            cal_calls, s.budget, s.drift, transform, s.confidence, per_prompt=True
        )
        tests[name] = test

        def alarm(e: EpisodeResult, n: str = name, t: episodic.EpisodeTest = test) -> int | None:
            return episodic.first_alarm(sig.episode_calls(e, n, contrasts), t)

        detectors[f"episode test ({name})"] = _per_episode(runs, alarm, info.steps_per_call, s)
        cold_thr, warm_thr = thresholds[name] = sig.call_thresholds(
            cal, name, contrasts, s.quantile
        )

        def first_flag(
            e: EpisodeResult, n: str = name, ct: float = cold_thr, wt: float = warm_thr
        ) -> int | None:
            calls = sig.episode_calls(e, n, contrasts)
            return next(
                (j for j, c in enumerate(calls) if c.score > (wt if c.kind == "warm" else ct)), None
            )

        detectors[f"per-call flag ({name})"] = _per_episode(
            runs, first_flag, info.steps_per_call, s
        )
    id_calls = [c for e in runs["none"] for c in sig.call_traces(e)]
    call_rate = {
        kind: round(
            float(
                np.mean(
                    [
                        contrasts.score(c) > thresholds["contrast"][c.warm]
                        for c in id_calls
                        if c.warm is (kind == "warm")
                    ]
                )
            ),
            4,
        )
        for kind in ("cold", "warm")
    }
    cold, warm = thresholds["contrast"]
    served = ServedCalibration(contrasts.cold, contrasts.warm, cold, warm, tests["contrast"].wire())
    return ShiftReport(
        settings=s,
        success=success,
        nfe=nfe,
        per_call_auroc=per_call,
        per_episode=detectors,
        call_false_alarm_rate=call_rate,
        served=served,
        baseline=None if baseline is None else _baseline(baseline, groups, s, pool),
    )


def _baseline(
    spec: PlannerSpec, groups: dict[str, list[Any]], s: ShiftSettings, pool: EvalPool | None
) -> BaselineReport:
    """Per-call AUROC of the rectified-flow policy's flow-matching-loss score (its own cold
    rollouts of the same episodes)."""
    if make_planner(spec).info.objective != "rf":
        raise ValueError(f"{spec.target}: the baseline must be a rectified-flow checkpoint")
    mine = {k: v for k, v in groups.items() if k != "calibration"}
    runs = _run(spec, mine, s, Chunking(), pool, "ood baseline")
    ids = [v for e in runs["none"] for v in e.scores]
    return BaselineReport(
        per_call_auroc={
            k: round(auroc(ids, [v for e in runs[k] for v in e.scores]), 4)
            for k in runs
            if k != "none"
        },
        success={k: round(float(np.mean([e.success for e in v])), 4) for k, v in runs.items()},
    )
