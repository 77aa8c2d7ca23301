"""The OOD benchmark over several kinds of shift, per call and per episode (``geco ood``).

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
score and every alternative are computed from the same calls (``geco.sim.ood_signals``).
Per call: AUROC of each signal, ID test calls against each shift's calls. Per episode: the
fraction of ID test episodes each detector stops, of each shift's episodes, the Time Saved
(``1 − t_stop / T_total`` averaged over the shift's episodes, 0 when never stopped) and the
calls to detection. The rectified-flow baseline's flow-matching-loss score comes from its own
cold rollouts of the same episodes.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geco.checkpoint import load_config, load_state_dict, model_card, save_checkpoint
from geco.config import GeCOConfig, OODConfig, replace
from geco.ood import auroc
from geco.sim import ood_signals as sig
from geco.sim.evaluate import EvalPool, run_episodes
from geco.sim.ood import time_saved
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
) -> dict[str, Any]:
    """Stopped fraction, Time Saved and calls to detection of one detector, per group."""
    out: dict[str, Any] = {}
    for name, group in runs.items():
        if name == "calibration":
            continue
        stops = [stop(e) for e in group]
        hit = [j for j in stops if j is not None]
        saved = [time_saved(j, steps_per_call, s.episode_steps) for j in stops]
        out[name] = {
            "stopped": round(float(np.mean([j is not None for j in stops])), 4),
            "time_saved": round(float(np.mean(saved)), 4),
            "calls_to_detection": round(float(np.mean(hit)) + 1.0, 2) if hit else None,
            "episodes": len(group),
        }
    return out


def run_shift_benchmark(
    geco: str,
    baseline: str | None,
    s: ShiftSettings,
    pool: EvalPool | None = None,
) -> dict[str, Any]:
    """The whole benchmark; ``report["served"]`` holds the calibrated configs to write."""
    info = make_planner(PlannerSpec(geco)).info
    if info.objective != "geco":
        raise ValueError(f"{geco}: the OOD policy must be a GeCO checkpoint")
    groups = _specs(s)
    probe = {"ood_score": "probe", "probe": {"max_steps": s.probe_steps, "tolerance": 0.0}}
    spec = PlannerSpec(geco, sampler=json.dumps({"warm_start": probe}))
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
    detectors: dict[str, dict[str, Any]] = {}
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
    report: dict[str, Any] = {
        "settings": {
            **asdict(s),
            "id_tasks": list(s.id_tasks),
            "ood_tasks": list(s.ood_tasks),
            "shifts": list(s.shifts),
        },
        "success": success,
        "nfe": nfe,
        "per_call_auroc": per_call,
        "per_episode": detectors,
        "call_false_alarm_rate": call_rate,
        "served": {
            "contrast_cold": contrasts.cold.model_dump(),
            "contrast_warm": contrasts.warm.model_dump(),
            "thresholds": dict(zip(("cold", "warm"), thresholds["contrast"], strict=True)),
            "episode": tests["contrast"].wire(),
        },
    }
    if baseline is not None:
        report["baseline"] = _baseline(baseline, groups, s, pool)
    return report


def _baseline(
    target: str, groups: dict[str, list[Any]], s: ShiftSettings, pool: EvalPool | None
) -> dict[str, Any]:
    """Per-call AUROC of the rectified-flow policy's flow-matching-loss score (its own cold
    rollouts of the same episodes)."""
    if make_planner(PlannerSpec(target)).info.objective != "rf":
        raise ValueError(f"{target}: the baseline must be a rectified-flow checkpoint")
    mine = {k: v for k, v in groups.items() if k != "calibration"}
    runs = _run(PlannerSpec(target), mine, s, Chunking(), pool, "ood baseline")
    ids = [v for e in runs["none"] for v in e.scores]
    return {
        "per_call_auroc": {
            k: round(auroc(ids, [v for e in runs[k] for v in e.scores]), 4)
            for k in runs
            if k != "none"
        },
        "success": {k: round(float(np.mean([e.success for e in v])), 4) for k, v in runs.items()},
    }


def served_config(cfg: GeCOConfig, report: dict[str, Any]) -> GeCOConfig:
    """The checkpoint's config serving the calibrated contrast, flags and episode test."""
    from geco.config import ContrastScore

    served, s = report["served"], report["settings"]
    provenance: dict[str, float | int | str] = {
        "quantile": s["quantile"],
        "data": "meta-world warm rollouts (contrast): " + ",".join(s["id_tasks"]),
        "episodes_per_task": s["calibration_episodes"],
        "seed": CALIBRATION_SEED,
    }
    test = episodic.EpisodeTest.from_wire(served["episode"])
    ood = sig.served_ood(
        cfg.ood,
        ContrastScore(**served["contrast_cold"]),
        served["thresholds"]["cold"],
        sig.episode_config(test),
        provenance,
    )
    ws = cfg.sampler.warm_start
    warm_ood = sig.served_ood(
        ws.ood or OODConfig(),
        ContrastScore(**served["contrast_warm"]),
        served["thresholds"]["warm"],
        None,
        provenance,
    )
    warm_start = ws.model_copy(
        update={
            "ood_score": "contrast",
            "ood": warm_ood,
            "probe": ws.probe.model_copy(
                update={"max_steps": sig.EARLY_STEP + 1, "tolerance": 0.0}
            ),
        }
    )
    return replace(cfg, ood=ood, sampler=cfg.sampler.model_copy(update={"warm_start": warm_start}))


def write_served(path: str | os.PathLike[str], report: dict[str, Any]) -> None:
    cfg = served_config(load_config(path), report)
    folder = Path(path)
    card = folder / "README.md"
    text = card.read_text() if card.is_file() else model_card(cfg)
    save_checkpoint(path, cfg, load_state_dict(path), text)


SHIFT_NAMES = {
    "none": "ID test",
    "task": "task shift",
    "scene": "scene shift",
    "layout": "layout shift",
    "sensor": "sensor shift",
    "instruction": "instruction mismatch",
    "lighting": "lighting shift",
}


def markdown(report: dict[str, Any]) -> str:
    shifts = list(report["per_call_auroc"]["contrast"])
    head = " | ".join(SHIFT_NAMES[k] for k in shifts)
    lines = [
        "### Per call: AUROC, ID test calls vs each shift's calls",
        "",
        f"| signal | {head} |",
        "|---|" + "---:|" * len(shifts),
    ]
    names = {
        "contrast": "**GeCO contrast (served)**",
        "norm": "GeCO norm (served before the contrast)",
        "nfe": "NFE used",
        "early": "−r₂ (early residual alone)",
    }
    for name, row in report["per_call_auroc"].items():
        lines.append(f"| {names[name]} | " + " | ".join(f"{row[k]:.3f}" for k in shifts) + " |")
    if "baseline" in report:
        row = report["baseline"]["per_call_auroc"]
        lines.append(
            "| baseline: flow-matching loss (RF, cold) | "
            + " | ".join(f"{row[k]:.3f}" for k in shifts)
            + " |"
        )
    lines += [
        "",
        "### Per episode: stopped (%), Time Saved (%), calls to detection",
        "",
        "| detector | ID test stopped | " + " | ".join(SHIFT_NAMES[k] for k in shifts) + " |",
        "|---|---:|" + "---:|" * len(shifts),
    ]
    for name, row in report["per_episode"].items():
        cells = [f"{100 * row['none']['stopped']:.1f}"]
        for k in shifts:
            r = row[k]
            calls = "–" if r["calls_to_detection"] is None else f"{r['calls_to_detection']:.1f}"
            cells.append(f"{100 * r['stopped']:.0f} / {100 * r['time_saved']:.0f} / {calls}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    success = report["success"]
    lines += [
        "",
        "Success (warm, as served): "
        + ", ".join(f"{SHIFT_NAMES.get(k, k)} {v:.3f}" for k, v in success.items())
        + ".",
        "Per-call flag false-alarm rate on ID test calls: "
        + ", ".join(f"{k} {100 * v:.1f} %" for k, v in report["call_false_alarm_rate"].items())
        + ".",
    ]
    return "\n".join(lines) + "\n"


def write_report(out: str | os.PathLike[str], report: dict[str, Any]) -> Path:
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "ood-shifts.json").write_text(json.dumps(report, indent=1) + "\n")
    (folder / "ood-shifts.md").write_text(markdown(report))
    return folder


__all__ = [
    "ShiftSettings",
    "markdown",
    "quick_settings",
    "run_shift_benchmark",
    "served_config",
    "write_report",
    "write_served",
]
