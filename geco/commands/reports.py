"""What ``geco eval`` and ``geco ood`` print and write to ``--out``: markdown tables and report
folders, rendered from a report's JSON form (a fresh report's or one read back from disk).

The benchmarks under ``benchmarks/metaworld`` build their pages from the same tables.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from geco.sim.rollout import EpisodeResult

Report = Mapping[str, Any]

# --- geco eval -------------------------------------------------------------------------------


def eval_markdown(summary: Report) -> str:
    """The per-task table of a ``geco.sim.evaluate.evaluate`` summary."""
    rows = [
        "| task | success | mean NFE | calls | mean steps | seconds |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for task, t in summary["per_task"].items():
        rows.append(
            f"| {task} | {t['success']:.2f} | {t['mean_nfe']:.2f} | {t['calls']} | "
            f"{t['mean_steps']:.0f} | {t['seconds']:.1f} |"
        )
    m = summary["mean"]
    rows.append(
        f"| **mean** | **{m['success']:.2f}** | **{m['mean_nfe']:.2f}** | {m['calls']} | | "
        f"{m['wall_seconds']:.1f} (wall) |"
    )
    return "\n".join(rows) + "\n"


def write_eval(
    out: str | os.PathLike[str], summary: Report, results: Sequence[EpisodeResult]
) -> Path:
    """``eval.json`` (summary + per-episode NFE and scores) and ``eval.md`` in folder ``out``."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    payload = {**summary, "episodes": [asdict(r) for r in results]}
    (folder / "eval.json").write_text(json.dumps(payload, indent=1) + "\n")
    m = summary["mean"]
    head = (
        f"# Evaluation of `{summary['planner']['target']}`\n\n"
        f"{summary['planner']['objective']}, K_max/steps {m['max_steps']}, τ {m['tolerance']}, "
        f"{summary['settings']['episodes']} episodes per task of at most "
        f"{summary['settings']['episode_steps']} steps, seed {summary['settings']['seed']}; "
        f"{m['env_steps_per_second']:.0f} env steps/s.\n\n"
    )
    (folder / "eval.md").write_text(head + eval_markdown(summary))
    return folder


# --- geco ood --per-call ---------------------------------------------------------------------


def call_detection_markdown(report: Report) -> str:
    """One row per detector of a ``geco.sim.call_detection`` report."""
    rows = [
        "| method | AUROC | TNR (%) | TPR (%) | Time Saved (%) | ID aborted (%) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in report["rows"]:
        rows.append(
            f"| {r['method']} | {r['auroc']:.3f} | {100 * r['tnr']:.1f} | {100 * r['tpr']:.1f} "
            f"| {100 * r['time_saved']:.1f} | {100 * r['id_aborted']:.1f} |"
        )
    return "\n".join(rows) + "\n"


def write_call_detection(out: str | os.PathLike[str], report: Report) -> Path:
    """``ood.json``, ``ood.md`` and ``roc.png`` in folder ``out``."""
    from geco.commands.plots import roc_curves

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "ood.json").write_text(json.dumps(report, indent=1) + "\n")
    s = report["settings"]
    head = (
        f"# OOD detection: {', '.join(s['id_tasks'])} (ID) vs {', '.join(s['ood_tasks'])} (OOD)"
        f"\n\nK_max {s['max_steps']}, J = {s['calls_per_episode']} calls per episode, "
        f"thresholds at the ID calibration quantile {s['quantile']}.\n\n"
    )
    (folder / "ood.md").write_text(head + call_detection_markdown(report))
    roc_curves(report["rows"], folder / "roc.png")
    return folder


# --- geco ood (the shifts) -------------------------------------------------------------------

SHIFT_NAMES = {
    "none": "ID test",
    "task": "task shift",
    "scene": "scene shift",
    "layout": "layout shift",
    "sensor": "sensor shift",
    "instruction": "instruction mismatch",
    "lighting": "lighting shift",
}


def shift_markdown(report: Report) -> str:
    """Per-call AUROC and per-episode stops of a ``geco.sim.shift_detection`` report."""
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


def write_shift_detection(out: str | os.PathLike[str], report: Report) -> Path:
    """``ood-shifts.json`` and ``ood-shifts.md`` in folder ``out``."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "ood-shifts.json").write_text(json.dumps(report, indent=1) + "\n")
    (folder / "ood-shifts.md").write_text(shift_markdown(report))
    return folder
