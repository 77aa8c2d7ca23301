"""PNG figures (matplotlib, headless) of the commands' reports and the benchmarks: NFE along
rollouts, NFE histograms, ROC curves."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geco.sim.rollout import EpisodeResult


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike[str]) -> Path:
    """Write ``fig`` as a PNG at ``path`` (folders made) and close it."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    _pyplot().close(fig)
    return out


def nfe_along_rollouts(
    episodes: Sequence[EpisodeResult],
    path: str | os.PathLike[str],
    steps_per_call: int,
    max_steps: int,
    per_task: int = 1,
    max_tasks: int = 6,
) -> Path:
    """NFE of each planning call against the env step it was made at (the paper's Figure 3
    idea: where does the policy think harder?), for the first episodes of up to ``max_tasks``
    tasks, successful ones first."""
    plt = _pyplot()
    tasks = list(dict.fromkeys(e.task for e in episodes))[:max_tasks]
    fig, axes = plt.subplots(len(tasks), 1, figsize=(7, 1.8 * len(tasks) + 0.6), squeeze=False)
    for ax, task in zip(axes[:, 0], tasks, strict=True):
        mine = sorted((e for e in episodes if e.task == task), key=lambda e: not e.success)
        for e in mine[:per_task]:
            steps = np.arange(len(e.nfe)) * steps_per_call
            label = f"layout {e.seed}: {'success' if e.success else 'failure'} at {e.steps}"
            ax.step(steps, e.nfe, where="post", marker="o", ms=3, label=label)
        ax.set_ylim(0, max_steps + 1)
        ax.set_ylabel("NFE")
        ax.set_title(task, fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
    axes[-1, 0].set_xlabel("env step of the planning call")
    return save_figure(fig, path)


def nfe_histogram(nfe: Mapping[str, Sequence[int]], path: str | os.PathLike[str]) -> Path:
    """Distribution of NFE per planning call, one step histogram per label (e.g. K_max)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    top = max((max(v) for v in nfe.values() if len(v)), default=1)
    bins = np.arange(0.5, top + 1.5)
    for label, values in nfe.items():
        ax.hist(values, bins=bins, histtype="step", density=True, lw=1.5, label=label)
    ax.set_xlabel("NFE per planning call")
    ax.set_ylabel("fraction of calls")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def roc_points(negatives: Sequence[float], positives: Sequence[float]) -> tuple[Any, Any]:
    """(false-positive rate, true-positive rate) over every threshold, positives scoring high."""
    neg, pos = np.asarray(negatives, float), np.asarray(positives, float)
    thresholds = np.unique(np.concatenate([neg, pos]))[::-1]
    fpr = [0.0] + [float(np.mean(neg >= t)) for t in thresholds]
    tpr = [0.0] + [float(np.mean(pos >= t)) for t in thresholds]
    return np.array(fpr), np.array(tpr)


def roc_curves(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike[str]) -> Path:
    """ROC curves of the OOD detectors (a ``geco.sim.call_detection`` report's JSON rows: OOD
    calls are positives)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.8, 4.4))
    for row in rows:
        fpr, tpr = roc_points(row["scores"]["id"], row["scores"]["ood"])
        ax.plot(fpr, tpr, lw=1.5, label=f"{row['method']} (AUROC {row['auroc']:.2f})")
    ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=1)
    ax.set_xlabel("false-positive rate (ID calls flagged)")
    ax.set_ylabel("true-positive rate (OOD calls flagged)")
    ax.legend(fontsize=7, loc="lower right")
    return save_figure(fig, path)
