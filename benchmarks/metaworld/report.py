"""RESULTS.md, results.json and the default checkpoint's model card."""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from benchmarks.metaworld.tables import (
    Summary,
    Timing,
    per_task_table,
    tau_table,
    timings_table,
)
from geco.checkpoint import load_config, load_state_dict, model_card, save_checkpoint
from geco.commands.reports import call_detection_markdown as ood_table
from geco.sim.call_detection import CallDetectionReport
from recipes.metaworld_profiles import Profile


@dataclass(frozen=True)
class Tables:
    """The evaluations behind Table 1 (label, summary), the α ablation (α, summary) and the τ
    ablation (τ, summary); summaries are ``geco.sim.evaluate``'s, kept as they come."""

    table1: list[tuple[str, Summary]]
    alpha: list[tuple[float, Summary]]
    tau: list[tuple[float, Summary]]

    def to_json(self) -> dict[str, Any]:
        return {
            name: [(label, dict(s)) for label, s in rows]
            for name, rows in (("table1", self.table1), ("alpha", self.alpha), ("tau", self.tau))
        }


@dataclass(frozen=True)
class RunResults:
    """What ``results.json`` holds (``to_json``): τ*, the tables, the served OOD report
    (without its per-call scores), the stage timings and ``recipes.lanes.train_all``'s
    per-model training figures, kept as they come."""

    command: str
    tau: float
    tables: Tables
    ood: CallDetectionReport
    timings: dict[str, Timing]
    trained: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {
            "command": self.command,
            "tau": self.tau,
            "tables": self.tables.to_json(),
            "ood": _without_scores(self.ood),
            "timings": {k: t.to_json() for k, t in self.timings.items()},
            "trained": self.trained,
        }


def _without_scores(report: CallDetectionReport) -> dict[str, Any]:
    payload = report.to_json()
    return {
        **payload,
        "rows": [{k: v for k, v in r.items() if k != "scores"} for r in payload["rows"]],
    }


def _claims(tables: Tables, ood: CallDetectionReport, full: CallDetectionReport) -> str:
    t1 = dict(tables.table1)
    success = {k: v["mean"]["success"] for k, v in t1.items()}
    rf_top = max((k for k in success if k.startswith("RF")), key=lambda k: int(k.split()[1]))
    geco_low = min((k for k in success if k.startswith("GeCO")), key=lambda k: int(k.split()[-1]))
    k20 = next((v for k, v in t1.items() if k == "GeCO, K_max 20"), None)
    alpha = {a: s["mean"]["success"] for a, s in tables.alpha}
    rows = {r.method: r.auroc for r in ood.rows}
    base = next((v for k, v in rows.items() if k.startswith("Baseline")), None)
    raw = next(v for k, v in rows.items() if k.startswith("GeCO (raw"))
    lines = [
        f"- {geco_low} vs {rf_top}: success {success[geco_low]:.3f} vs {success[rf_top]:.3f} — "
        + ("holds" if success[geco_low] >= success[rf_top] else "does not hold"),
    ]
    if k20 is not None:
        nfe = k20["mean"]["mean_nfe"]
        lines.append(f"- GeCO mean NFE at K_max 20: {nfe:.2f} (claim: well under 20)")
    if 1.0 in alpha and len(alpha) > 1:
        worst = min(alpha, key=lambda a: alpha[a])
        lines.append(
            "- α = 1.0 success "
            f"{alpha[1.0]:.3f}; the others "
            + ", ".join(f"{a:g}: {v:.3f}" for a, v in alpha.items() if a != 1.0)
            + (" — α = 1.0 is the worst" if worst == 1.0 else " — α = 1.0 is not the worst")
        )
    if base is not None:
        lines.append(
            f"- OOD AUROC: GeCO raw score {raw:.3f} vs flow-matching loss {base:.3f} "
            "(paper: 0.93 vs 0.53)"
        )
    best = max(full.rows, key=lambda r: r.auroc)
    lines.append(f"- Without early exit the best GeCO score is {best.method}: {best.auroc:.3f}")
    return "\n".join(lines) + "\n"


def _ood_per_task(ood: CallDetectionReport) -> str:
    """Per held-out task: how often each policy still succeeds, and the AUROC of each score."""
    rows = ood.rows
    head = "| held-out task | GeCO success | RF success | " + " | ".join(
        f"AUROC {r.method}" for r in rows
    )
    lines = [head + " |", "|---|" + "---:|" * (2 + len(rows))]
    geco, base = ood.success["geco"], ood.success.get("baseline", {})
    for task, rate in geco["ood_per_task"].items():
        rf = base.get("ood_per_task", {}).get(task)
        cells = [f"{r.auroc_per_task[task]:.3f}" for r in rows]
        rf_cell = "" if rf is None else f"{rf:.2f}"
        lines.append(f"| {task} | {rate:.2f} | {rf_cell} | " + " | ".join(cells) + " |")
    parts = {k: v for k, v in geco.items() if k != "ood_per_task"}
    return "\n".join(lines) + f"\n\nGeCO rollout success by part: {json.dumps(parts)}.\n"


def write_results(
    out: Path, p: Profile, results: RunResults, full: CallDetectionReport, results_md: str | None
) -> str:
    """Write ``results.json`` and ``RESULTS.md`` into ``out`` (and ``results_md``); the text.

    ``results.ood``: the OOD report as served (with the baseline); ``full``: without early
    exit."""
    command, tau, tables, ood = results.command, results.tau, results.tables, results.ood
    alpha_rows = [(f"α = {a:g}", s) for a, s in tables.alpha]
    machine = (
        f"{platform.machine()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}"
    )
    ood_s = ood.settings
    text = "\n".join(
        [
            f"# Meta-World benchmark ({p.name})",
            "",
            "> A reproduction of the paper's tables: the models this run trained, at the τ* it "
            "chose. What the bundled models do as served: `benchmarks/RESULTS.md`.",
            "",
            f"Command: `{command}` — {machine}.",
            f"{len(p.tasks)} tasks, {p.demos} demos each; MLP {p.network}, {p.train_steps} "
            f"steps at batch {p.batch_size}; chunks of 16, 8 executed per call; episodes of at "
            f"most {p.episode_steps} steps.",
            "",
            f"## Table 1: efficiency vs performance ({p.episodes} episodes per task, τ* = {tau:g})",
            "",
            per_task_table(tables.table1),
            f"## α ablation (K_max {p.ablation_k}, τ*; α = 0.8 is the Table 1 model)",
            "",
            per_task_table(alpha_rows, first="α"),
            f"## τ ablation (K_max {p.ablation_k}, {p.ablation_episodes} episodes per task on "
            "separate layouts; τ* = the largest τ within "
            f"{p.tau_slack} of the best success)",
            "",
            tau_table(tables.tau, tau),
            f"## OOD detection (K_max {ood_s.max_steps}; ID {', '.join(ood_s.id_tasks)}; "
            f"OOD {', '.join(ood_s.ood_tasks)})",
            "",
            f"As served (τ* = {tau:g}; these thresholds are in the checkpoints):",
            "",
            ood_table(ood.to_json()),
            "Without early exit (τ = 0: every call runs all K_max steps):",
            "",
            ood_table(full.to_json()),
            "TPR: ID calls left unflagged; TNR: OOD calls flagged (the paper's naming).",
            "",
            _ood_per_task(ood),
            "## Claims",
            "",
            _claims(tables, ood, full),
            "## Timings",
            "",
            timings_table(results.timings),
            "Plots: `plots/nfe_rollouts.png`, `plots/nfe_histogram.png`, `plots/roc.png`, "
            "`plots/roc_no_early_exit.png`.",
            "",
        ]
    )
    (out / "RESULTS.md").write_text(text)
    if results_md:
        Path(results_md).write_text(text)
    (out / "results.json").write_text(json.dumps(results.to_json(), indent=1, default=str) + "\n")
    return text


def write_model_card(path: Path, summary: Summary, ood: CallDetectionReport, command: str) -> None:
    """The main checkpoint's README.md: its evaluation, its OOD thresholds, how it was built."""
    cfg = load_config(path)
    m = summary["mean"]
    results: dict[str, object] = {
        "tasks": ", ".join(summary["per_task"]),
        f"success (K_max {m['max_steps']}, τ {m['tolerance']}, {summary['settings']['episodes']} "
        "episodes per task)": m["success"],
        "mean NFE per call": m["mean_nfe"],
        **{f"success {t}": v["success"] for t, v in summary["per_task"].items()},
        "OOD score threshold": cfg.ood.score_threshold,
        "OOD moving-average threshold": cfg.ood.moving_average.threshold,
        "OOD leaky bucket (τ, λ, B)": (
            cfg.ood.leaky_bucket.tau,
            cfg.ood.leaky_bucket.leak,
            cfg.ood.leaky_bucket.capacity,
        ),
        "OOD AUROC (raw score, held-out tasks)": next(
            r.auroc for r in ood.rows if r.method.startswith("GeCO (raw")
        ),
    }
    card = model_card(cfg, results) + f"\n## Rebuild\n\n`{command}`\n"
    save_checkpoint(path, cfg, load_state_dict(path), card)
