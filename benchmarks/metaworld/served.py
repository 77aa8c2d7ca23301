"""The bundled state model as served, call by call: the runs behind ``RESULTS.md``'s plots.

    python -m benchmarks.metaworld.served [--out runs/served] [--resume] [--episodes 50]

Four rows of ``WARM.md``'s cold-against-warm table, on its layouts (seed 0: 50 episodes per
MT10 task, 20 per held-out task): GeCO cold and warm-started with the checkpoint's own served
defaults (K_max 10, τ 2; warm calls K_max 2), and rectified flow (5 Euler steps) cold and
warm-started (SDEdit t₀ 0.4), whose served OOD score is the flow-matching-loss proxy.
Writes ``served.json`` (per row: success, NFE per call, per-call AUROC, and every call's NFE
and served score) and two plots to ``--results``:

- ``roc_served.png``: true-positive rate (held-out-task calls flagged) against false-positive
  rate (MT10 calls flagged) of each row's served score, over every threshold;
- ``nfe_warm_cold.png``: the distribution of NFE per planning call, cold against warm.

Needs the RF checkpoint of ``benchmarks.metaworld.warm`` (``--rf``; its ``--train-rf`` makes
one). The GeCO rows are deterministic: they repeat ``WARM.md``'s figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.metaworld.warm import (
    BUNDLED,
    FULL_SIZES,
    Bench,
    Layouts,
    rf_unfinished,
    warm_start_json,
)
from benchmarks.metaworld.warm_results import summarize
from geco.commands.plots import roc_points, save_figure
from geco.sim.evaluate import EvalPool
from geco.sim.rollout import Chunking, EpisodeResult

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "metaworld" / "results"
RF = ROOT / "runs" / "warm-rf" / "checkpoints" / "rf"
RF_STEPS = 5
RF_START_TIME = 0.4  # WARM.md's chosen SDEdit start for rectified flow's warm calls


@dataclass(frozen=True)
class ServedRow:
    """One configuration as served: its figures and every planning call's NFE and score."""

    name: str
    success: float
    mean_nfe: float
    mean_nfe_after_first: float
    auroc: float
    nfe: list[int]  # per MT10 call
    id_scores: list[float]  # per MT10 call: the served ood_score
    ood_scores: list[float]  # per held-out-task call


@dataclass(frozen=True)
class ServedRun:
    """The run; ``to_json`` is its ``served.json``."""

    command: str
    seconds: float
    episodes: int  # per MT10 task
    ood_episodes: int  # per held-out task
    rows: list[ServedRow]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _row(name: str, ids: Sequence[EpisodeResult], oods: Sequence[EpisodeResult]) -> ServedRow:
    s = summarize(ids, oods)
    if s.auroc is None:
        raise ValueError(f"{name}: no held-out episodes to score (--ood-episodes must be > 0)")
    return ServedRow(
        name=name,
        success=round(s.success, 4),
        mean_nfe=round(s.mean_nfe, 3),
        mean_nfe_after_first=round(s.mean_nfe_after_first, 3),
        auroc=round(s.auroc, 4),
        nfe=[n for e in ids for n in e.nfe],
        id_scores=[round(x, 5) for e in ids for x in e.scores],
        ood_scores=[round(x, 5) for e in oods for x in e.scores],
    )


def measure(b: Bench, rf: Path | None) -> list[ServedRow]:
    """The rows (rectified flow's when ``rf`` names its checkpoint), cached in ``b.out``."""
    kw: Layouts = {"ood_episodes": b.sizes.ood_episodes}
    rf_warm = warm_start_json({"rf_start_time": RF_START_TIME})
    runs = {
        "GeCO cold": b.episodes("served/geco cold", b.geco, Chunking(), **kw),
        "GeCO warm (served defaults)": b.episodes(
            "served/geco warm", b.geco, Chunking(mode="warm"), **kw
        ),
    }
    if rf is not None:
        runs[f"RF {RF_STEPS} steps cold (flow-matching loss)"] = b.episodes(
            "served/rf cold", str(rf), Chunking(), max_steps=RF_STEPS, **kw
        )
        runs[f"RF {RF_STEPS} steps warm, t₀ {RF_START_TIME:g} (flow-matching loss)"] = b.episodes(
            "served/rf warm", str(rf), Chunking(mode="warm"), rf_warm, max_steps=RF_STEPS, **kw
        )
    return [_row(name, ids, oods) for name, (ids, oods) in runs.items()]


def plot_roc(rows: Sequence[ServedRow], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4.6))
    for row, style in zip(rows, ("-", "-", "--", "--"), strict=False):
        fpr, tpr = roc_points(row.id_scores, row.ood_scores)
        ax.plot(fpr, tpr, style, lw=1.6, label=f"{row.name}: AUROC {row.auroc:.3f}")
    ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=1)
    ax.set_xlabel("false-positive rate (MT10 calls flagged)")
    ax.set_ylabel("true-positive rate (held-out-task calls flagged)")
    ax.set_title("Per-call OOD score as served, MT10 vs held-out tasks", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    return save_figure(fig, path)


def plot_nfe(rows: Sequence[ServedRow], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    geco = [r for r in rows if r.name.startswith("GeCO")]
    top = max(max(r.nfe) for r in geco)
    bins = np.arange(0.5, top + 1.5).tolist()
    fig, ax = plt.subplots(figsize=(5.6, 3.6))
    for row in geco:
        label = f"{row.name}\n{row.mean_nfe:.3f} NFE per call, success {row.success:.3f}"
        ax.hist(row.nfe, bins=bins, histtype="step", lw=1.8, density=True, label=label)
    ax.set_xticks(range(1, top + 1))
    ax.set_xlabel("NFE per planning call (field evaluations)")
    ax.set_ylabel("fraction of calls (MT10)")
    ax.set_title("NFE per call, warm-started against cold (K_max 10, τ 2)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    return save_figure(fig, path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "served")
    parser.add_argument("--results", type=Path, default=RESULTS, help="JSON and plots here")
    parser.add_argument("--rf", type=Path, default=RF, help="the RF checkpoint")
    parser.add_argument("--episodes", type=int, default=FULL_SIZES.episodes, help="per task")
    parser.add_argument("--ood-episodes", type=int, default=FULL_SIZES.ood_episodes)
    parser.add_argument("--workers", type=int, default=FULL_SIZES.workers)
    parser.add_argument("--resume", action="store_true", help="reuse the rows in --out")
    parser.add_argument("--no-rf", action="store_true", help="the GeCO rows only")
    args = parser.parse_args(argv)
    why = None if args.no_rf else rf_unfinished(args.rf)
    if why is not None:
        parser.error(f"{args.rf}: {why} (python -m benchmarks.metaworld.warm --train-rf)")
    torch.set_num_threads(1)
    sizes = replace(
        FULL_SIZES, episodes=args.episodes, ood_episodes=args.ood_episodes, workers=args.workers
    )
    started = time.perf_counter()
    pool = EvalPool(sizes.workers) if sizes.workers > 1 else None
    try:
        bench = Bench(sizes, args.out, pool, args.resume, str(BUNDLED), str(args.rf))
        rows = measure(bench, None if args.no_rf else args.rf)
    finally:
        if pool is not None:
            pool.close()
    flags = sys.argv[1:] if argv is None else argv
    run = ServedRun(
        command=" ".join(["python", "-m", "benchmarks.metaworld.served", *flags]),
        seconds=round(time.perf_counter() - started, 1),
        episodes=sizes.episodes,
        ood_episodes=sizes.ood_episodes,
        rows=rows,
    )
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "served.json").write_text(json.dumps(run.to_json()) + "\n")
    print(plot_roc(rows, args.results / "roc_served.png"))
    print(plot_nfe(rows, args.results / "nfe_warm_cold.png"))
    for row in rows:
        print(
            f"{row.name}: success {row.success:.3f}, NFE {row.mean_nfe:.2f} "
            f"({row.mean_nfe_after_first:.2f} after the first call), AUROC {row.auroc:.3f}"
        )


if __name__ == "__main__":
    main()
