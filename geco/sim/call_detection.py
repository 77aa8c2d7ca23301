"""Per-call OOD detection on Meta-World, the paper's §4.3 experiment: is a planning call in or
out of distribution? (``geco ood --per-call``; the shift benchmark is ``shift_detection``.)

Split (documented in ``benchmarks/metaworld/README.md``): the policy is the MT10 policy, so the
in-distribution (ID) tasks are MT10 with fresh, never-demonstrated layouts; the out-of-
distribution (OOD) tasks are ``HELD_OUT`` (five Meta-World tasks outside MT10, each with its own
instruction, which the policy has never seen and maps to its null prompt).

Protocol: ID episodes are split into a calibration part (first ``calibration_episodes`` layouts
of each task), which sets every threshold at its ``quantile`` (the TPR ≈ 90 % operating point of
``geco.ood.calibrate``), and a test part. Per episode ``calls_per_episode`` planning calls are
drawn at random (with replacement when it has fewer), so long failing episodes do not outweigh
short successful ones. TPR is the fraction of ID test calls left unflagged and TNR the fraction
of OOD calls flagged (the paper's naming). Time Saved: each OOD episode is terminated at its
first flagged call, ``1 − t_report / T_total`` (0 when never flagged), averaged over OOD
episodes; "ID aborted" is the fraction of ID test episodes such a rule would have stopped.

Scores: GeCO's raw final field norm, its moving average over the last w residuals, its
leaky-bucket peak (``geco.ood``) and the number of steps the call used (its NFE: adaptive compute
read as a signal; it only carries information when τ is tight enough that some calls run to
K_max); the baseline is a rectified-flow policy's flow-matching-loss
proxy at t = 1 (one scalar per call, so it has no within-call filter).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from geco.checkpoint import load_config, load_state_dict, model_card, save_checkpoint
from geco.config import OODConfig, replace
from geco.ood import auroc, calibrate, leaky_bucket_peak, moving_average_final, time_saved
from geco.sim.evaluate import EvalPool, run_episodes
from geco.sim.planner import PlannerSpec, make_planner
from geco.sim.rollout import EpisodeResult, EvalSettings, episode_specs


@dataclass(frozen=True)
class CallDetectionSettings:
    id_tasks: tuple[str, ...]
    ood_tasks: tuple[str, ...]
    episodes: int = 20  # ID test episodes per task
    calibration_episodes: int = 10  # ID calibration episodes per task
    ood_episodes: int = 20  # per held-out task
    max_steps: int = 10  # K_max of GeCO and the Euler steps of the baseline (paper: 10)
    tolerance: float | None = None
    calls_per_episode: int = 20  # J
    quantile: float = 0.9
    episode_steps: int = 200
    seed: int = 0
    batch: int = 64
    workers: int = 1
    progress: bool = True


def _rollouts(
    spec: PlannerSpec, s: CallDetectionSettings, pool: EvalPool | None, desc: str
) -> dict[str, list[EpisodeResult]]:
    cal = episode_specs(s.id_tasks, s.calibration_episodes, s.seed)
    test = episode_specs(s.id_tasks, s.episodes, s.seed, first=s.calibration_episodes)
    ood = episode_specs(s.ood_tasks, s.ood_episodes, s.seed)
    settings = EvalSettings(
        tasks=s.id_tasks + s.ood_tasks,
        max_steps=s.max_steps,
        tolerance=s.tolerance,
        episode_steps=s.episode_steps,
        batch=s.batch,
        workers=s.workers,
        seed=s.seed,
        trace=True,
        progress=s.progress,
    )
    results, _ = run_episodes(spec, cal + test + ood, settings, desc, pool=pool)
    a, b = len(cal), len(cal) + len(test)
    return {"calibration": results[:a], "test": results[a:b], "ood": results[b:]}


@dataclass(frozen=True)
class DetectorRow:
    """One detector's figures: AUROC, TPR/TNR at its threshold, Time Saved, ID episodes it
    would have aborted, and the per-call values they come from (OOD calls are positives)."""

    method: str
    auroc: float
    tnr: float  # OOD calls flagged
    tpr: float  # ID test calls left unflagged
    time_saved: float
    id_aborted: float
    threshold: float
    auroc_per_task: dict[str, float]
    scores: dict[str, list[float]]  # "id" and "ood": the sampled calls' values


@dataclass(frozen=True)
class CallDetectionReport:
    """What ``run_call_detection`` measured; ``to_json`` is its ``ood.json``."""

    settings: CallDetectionSettings
    calibrated: OODConfig  # the GeCO checkpoint's thresholds, as calibrated
    success: dict[str, Any]  # per policy: rates per part, and per held-out task
    rows: list[DetectorRow]

    def to_json(self) -> dict[str, Any]:
        s = self.settings
        return {
            "settings": {**asdict(s), "id_tasks": list(s.id_tasks), "ood_tasks": list(s.ood_tasks)},
            "calibrated": self.calibrated.model_dump(),
            "success": self.success,
            "rows": [asdict(r) for r in self.rows],
        }


def _sample(episodes: Sequence[EpisodeResult], j: int, rng: np.random.Generator) -> list[list[int]]:
    """``j`` call indices per episode (with replacement when it made fewer than ``j`` calls)."""
    return [list(rng.choice(len(e.nfe), size=j, replace=len(e.nfe) < j)) for e in episodes]


def _detector(
    name: str,
    stat: Callable[[EpisodeResult], list[float]],
    threshold: float,
    runs: dict[str, list[EpisodeResult]],
    picks: dict[str, list[list[int]]],
    s: CallDetectionSettings,
    steps_per_call: int,
    strict: bool = True,
) -> DetectorRow:
    """AUROC, TPR/TNR at ``threshold`` and Time Saved for one per-call statistic."""

    def flagged(v: float) -> bool:
        return v > threshold if strict else v >= threshold

    per_call = {k: [stat(e) for e in runs[k]] for k in ("test", "ood")}
    id_vals = [v[i] for v, idx in zip(per_call["test"], picks["test"], strict=True) for i in idx]
    ood_vals = [v[i] for v, idx in zip(per_call["ood"], picks["ood"], strict=True) for i in idx]
    saved = []
    for values in per_call["ood"]:
        first = next((j for j, v in enumerate(values) if flagged(v)), None)
        saved.append(time_saved(first, steps_per_call, s.episode_steps))
    aborted = [any(flagged(v) for v in values) for values in per_call["test"]]
    by_task: dict[str, list[float]] = {}
    for e, values, idx in zip(runs["ood"], per_call["ood"], picks["ood"], strict=True):
        by_task.setdefault(e.task, []).extend(values[i] for i in idx)
    return DetectorRow(
        method=name,
        auroc=round(auroc(id_vals, ood_vals), 4),
        tnr=round(float(np.mean([flagged(v) for v in ood_vals])), 4),
        tpr=round(1.0 - float(np.mean([flagged(v) for v in id_vals])), 4),
        time_saved=round(float(np.mean(saved)), 4),
        id_aborted=round(float(np.mean(aborted)), 4),
        threshold=threshold,
        auroc_per_task={t: round(auroc(id_vals, v), 4) for t, v in by_task.items()},
        scores={"id": id_vals, "ood": ood_vals},
    )


def _success(runs: dict[str, list[EpisodeResult]]) -> dict[str, Any]:
    """Success rate of the rollouts per part, and per held-out task."""
    rates: dict[str, Any] = {
        k: round(float(np.mean([e.success for e in v])), 4) for k, v in runs.items()
    }
    tasks = dict.fromkeys(e.task for e in runs["ood"])
    rates["ood_per_task"] = {
        t: round(float(np.mean([e.success for e in runs["ood"] if e.task == t])), 4) for t in tasks
    }
    return rates


def run_call_detection(
    geco: PlannerSpec,
    baseline: PlannerSpec | None,
    s: CallDetectionSettings,
    pool: EvalPool | None = None,
    write_thresholds: bool = False,
) -> CallDetectionReport:
    """The experiment; with ``write_thresholds`` the calibrated thresholds go into the
    checkpoints' ``config.json`` (and their model cards)."""
    info = make_planner(geco).info
    if info.objective != "geco":
        raise ValueError(f"{geco.target}: the OOD policy must be a GeCO checkpoint")
    if baseline is not None and make_planner(baseline).info.objective != "rf":
        raise ValueError(f"{baseline.target}: the baseline must be a rectified-flow checkpoint")
    rng = np.random.default_rng(s.seed)
    runs = _rollouts(geco, s, pool, "ood geco")
    steps_per_call = info.steps_per_call
    picks = {k: _sample(runs[k], s.calls_per_episode, rng) for k in ("test", "ood")}
    cfg = load_config(geco.target)
    cal_cfg: OODConfig = calibrate(
        [r for e in runs["calibration"] for r in e.residuals or []], cfg.ood, s.quantile
    )
    window, bucket = cal_cfg.moving_average.window, cal_cfg.leaky_bucket
    assert cal_cfg.score_threshold is not None and cal_cfg.moving_average.threshold is not None
    assert bucket.capacity is not None

    def series(fn: Callable[[list[float]], float]) -> Callable[[EpisodeResult], list[float]]:
        return lambda e: [fn(r) for r in e.residuals or []]

    args = (runs, picks, s, steps_per_call)
    rows = [
        _detector("GeCO (raw score)", series(lambda r: r[-1]), cal_cfg.score_threshold, *args),
        _detector(
            f"GeCO (moving average, w={window})",
            series(lambda r: moving_average_final(r, window)),
            cal_cfg.moving_average.threshold,
            *args,
        ),
        _detector(
            f"GeCO (leaky bucket, λ={bucket.leak})",
            series(lambda r: leaky_bucket_peak(r, bucket.tau, bucket.leak)),
            bucket.capacity,
            *args,
            strict=False,
        ),
    ]
    # Adaptive compute as the signal: the steps a call took before its residual fell below τ.
    # Under a tight τ an unfamiliar condition tends not to converge within K_max.
    calibration_nfe = [n for e in runs["calibration"] for n in e.nfe]
    nfe_threshold = float(np.quantile(calibration_nfe, s.quantile))
    rows.append(
        _detector("GeCO (NFE used)", lambda e: [float(n) for n in e.nfe], nfe_threshold, *args)
    )
    success = {"geco": _success(runs)}
    if baseline is not None:
        base = _rollouts(baseline, s, pool, "ood baseline")
        cal_scores = [v for e in base["calibration"] for v in e.scores]
        threshold = float(np.quantile(cal_scores, s.quantile))
        base_picks = {k: _sample(base[k], s.calls_per_episode, rng) for k in ("test", "ood")}
        rows.insert(
            0,
            _detector(
                "Baseline (flow-matching loss, t=1)",
                lambda e: list(e.scores),
                threshold,
                base,
                base_picks,
                s,
                steps_per_call,
            ),
        )
        success["baseline"] = _success(base)
        if write_thresholds:
            _write(baseline.target, {"score_threshold": threshold}, s)
    if write_thresholds:
        _write(geco.target, cal_cfg.model_dump(exclude={"calibration"}), s)
    return CallDetectionReport(settings=s, calibrated=cal_cfg, success=success, rows=rows)


def _write(path: str, update: dict[str, Any], s: CallDetectionSettings) -> None:
    cfg = load_config(path)
    provenance = {
        "quantile": s.quantile,
        "data": "meta-world rollouts: " + ",".join(s.id_tasks),
        "episodes_per_task": s.calibration_episodes,
        "max_steps": s.max_steps,
        "seed": s.seed,
    }
    ood = replace(cfg.ood, **{**update, "calibration": provenance})
    new = replace(cfg, ood=ood)
    save_checkpoint(path, new, load_state_dict(path), model_card(new))
