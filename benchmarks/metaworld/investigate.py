"""Why two of the paper's claims did not hold in the full run, measured on a trained checkpoint.

The full run (``run.py``) picked τ* = 16 with its rule "the largest τ within 0.03 of the best
success" — a slack larger than the differences it was choosing between. This command re-runs the
evaluation stages on one GeCO checkpoint (no training), so the budget, τ and OOD questions can be
answered side by side:

1. budget × τ: success and mean NFE at K_max ∈ ``--k-max`` for each τ ∈ ``--taus``, on the
   Table 1 layouts (50 episodes per task by default);
2. OOD at each τ (and τ = 0, no early exit): AUROC, TNR / TPR, Time Saved of every detector of
   ``geco.sim.call_detection`` (raw score, moving average, leaky bucket, NFE used).

``--apply TAU`` then makes TAU the checkpoint's served default (K_max 10, as the OOD
experiment), writes the thresholds calibrated at TAU into its ``config.json`` and its evaluation
into its model card.

Usage: ``python -m benchmarks.metaworld.investigate [--checkpoint DIR] [--out DIR]
[--md PATH] [--apply TAU] [--quick]``. The default arguments reproduce
``benchmarks/metaworld/INVESTIGATION.md`` (about 25 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from benchmarks.metaworld.loaders import call_detection_from_json
from benchmarks.metaworld.report import write_model_card
from benchmarks.metaworld.run import Runner, _set_defaults, ood_settings_for
from geco.checkpoint import load_config
from geco.commands.reports import write_call_detection
from geco.sim.call_detection import CallDetectionReport, run_call_detection
from geco.sim.evaluate import EvalPool
from geco.sim.planner import PlannerSpec
from recipes.metaworld_profiles import FULL, QUICK, Profile

REFERENCE_RF20 = 0.980  # RF at 20 Euler steps, RESULTS.md Table 1 (same layouts)
REFERENCE_BASELINE_AUROC = 0.831  # the flow-matching-loss baseline, RESULTS.md (τ-independent)


class CheckpointRunner(Runner):
    """``Runner`` whose model names are checkpoint folders."""

    def ckpt(self, model: str) -> PlannerSpec:
        return PlannerSpec(model)


def _ood(
    checkpoint: str,
    p: Profile,
    tau: float,
    out: Path,
    pool: EvalPool | None,
    write: bool = False,
    resume: bool = False,
) -> CallDetectionReport:
    folder = out / f"ood-tau{tau:g}"
    if resume and not write and (folder / "ood.json").is_file():
        return call_detection_from_json(json.loads((folder / "ood.json").read_text()))
    settings = ood_settings_for(p, tau, progress=False)
    report = run_call_detection(
        PlannerSpec(checkpoint), None, settings, pool, write_thresholds=write
    )
    write_call_detection(folder, report.to_json())
    best = max(report.rows, key=lambda r: r.auroc)
    print(f"ood τ={tau:g}: best {best.method} AUROC {best.auroc:.3f}", flush=True)
    return report


def _grid_table(runner: Runner, ks: list[int], taus: list[float], weakest: str) -> str:
    head = "| τ | " + " | ".join(f"K_max {k}: success / NFE / {weakest}" for k in ks) + " |"
    lines = [head, "|---:|" + "---:|" * len(ks)]
    for tau in taus:
        cells = []
        for k in ks:
            s = runner.summaries[f"k{k}-tau{tau:g}"]
            m, weak = s["mean"], s["per_task"].get(weakest, {}).get("success", float("nan"))
            cells.append(f"{m['success']:.3f} / {m['mean_nfe']:.2f} / {weak:.2f}")
        lines.append(f"| {tau:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _ood_table(reports: dict[float, CallDetectionReport]) -> str:
    lines = [
        "| τ | detector | AUROC | TNR (%) | TPR (%) | Time Saved (%) | ID aborted (%) |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    for tau, report in reports.items():
        label = f"{tau:g}" + (" (no early exit)" if tau == 0 else "")
        for r in report.rows:
            rates = " | ".join(f"{100 * v:.1f}" for v in (r.tnr, r.tpr, r.time_saved, r.id_aborted))
            lines.append(f"| {label} | {r.method} | {r.auroc:.3f} | {rates} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--checkpoint", default="models/geco-metaworld-mt10")
    parser.add_argument("--out", default="runs/metaworld-investigate")
    parser.add_argument("--md", default=None, help="write the tables here (markdown)")
    parser.add_argument("--k-max", default=None, help="comma list of K_max (default 5,10,20)")
    parser.add_argument("--taus", default="2,4,8,16", help="comma list of τ")
    parser.add_argument("--ood-taus", default="16,8,4,2,0", help="τ of the OOD runs (0: none)")
    parser.add_argument(
        "--apply",
        type=float,
        default=None,
        metavar="TAU",
        help="make TAU the checkpoint's default and store its OOD thresholds",
    )
    parser.add_argument("--resume", action="store_true", help="reuse finished evaluations")
    parser.add_argument("--quick", action="store_true", help="smoke-test sizes")
    args = parser.parse_args()
    p = QUICK if args.quick else FULL
    if args.quick:  # the bundled checkpoint is an MT10 policy: keep its tasks, cut the sizes
        p = replace(p, tasks=FULL.tasks[:2], ood_tasks=FULL.ood_tasks[:1])
    ks = [int(k) for k in (args.k_max or ("5" if args.quick else "5,10,20")).split(",")]
    taus = [float(t) for t in args.taus.split(",")]
    ood_taus = [float(t) for t in args.ood_taus.split(",")]
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = "python -m benchmarks.metaworld.investigate " + shlex.join(sys.argv[1:])
    started = time.perf_counter()

    pool = EvalPool(p.workers) if p.workers > 1 else None
    try:
        runner = CheckpointRunner(p, out, pool, args.resume)
        for k in ks:
            for tau in taus:
                runner.eval(f"k{k}-tau{tau:g}", args.checkpoint, p.episodes, k, tau)
        reports = {
            tau: _ood(args.checkpoint, p, tau, out, pool, resume=args.resume) for tau in ood_taus
        }
        if args.apply is not None:
            _set_defaults(Path(args.checkpoint), args.apply, p.ood_k)
            applied = _ood(args.checkpoint, p, args.apply, out / "applied", pool, write=True)
            served = runner.eval(
                f"served-tau{args.apply:g}", args.checkpoint, p.episodes, p.ood_k, args.apply
            )
            trained_by = load_config(args.checkpoint).provenance.get("command", "run.py")
            rebuild = f"{trained_by}` (the weights), then `{command}` (τ and OOD thresholds)"
            write_model_card(Path(args.checkpoint), served, applied, rebuild)
    finally:
        if pool is not None:
            pool.close()

    weakest = p.tasks[0]
    text = "\n".join(
        [
            f"# Meta-World: budget, τ and OOD on `{args.checkpoint}`",
            "",
            f"Command: `{command}` — {time.perf_counter() - started:.0f} s, 1 torch thread "
            f"per process, {p.workers} evaluation processes.",
            "",
            f"## Budget × τ ({p.episodes} episodes per task, the Table 1 layouts)",
            "",
            f"Cells: average success / mean NFE / success on {weakest}. Reference: RF at 20 "
            f"Euler steps {REFERENCE_RF20:.3f} (RESULTS.md Table 1).",
            "",
            _grid_table(runner, ks, taus, weakest),
            f"## OOD at K_max {p.ood_k} for each τ (GeCO detectors)",
            "",
            "The flow-matching-loss baseline does not depend on GeCO's τ: AUROC "
            f"{REFERENCE_BASELINE_AUROC:.3f} in RESULTS.md.",
            "",
            _ood_table(reports),
        ]
    )
    (out / "investigation.md").write_text(text)
    if args.md:
        Path(args.md).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
