"""The Meta-World benchmark from scratch, in one command.

collect (expert demos, fresh layouts) → train (GeCO α=0.8 — whose K_max variants share one
checkpoint —, rectified flow, the α-ablation fields) → τ table (picks τ*) → Table 1 (RF at
5/10/20 steps vs GeCO at K_max 5/10/20/30) → α table → OOD (§4.3) → plots → RESULTS.md.

Usage: ``python -m benchmarks.metaworld.run [--quick] [--out DIR] [--resume]
[--results-md PATH]``. ``--quick`` is a smoke test of every stage (about 1–2 minutes on 2
cores); the full run is sized for about 90 minutes on 2 cores (see README.md).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any

import torch

from benchmarks.metaworld.report import RunResults, Tables, write_model_card, write_results
from benchmarks.metaworld.tables import Summary, Timing
from geco.checkpoint import load_config, load_state_dict, model_card, save_checkpoint
from geco.commands.plots import nfe_along_rollouts, nfe_histogram, roc_curves
from geco.commands.reports import write_call_detection, write_eval
from geco.config import replace as replace_config
from geco.sim.call_detection import CallDetectionSettings, run_call_detection
from geco.sim.collect import collect
from geco.sim.evaluate import EvalPool, evaluate
from geco.sim.planner import PlannerSpec
from geco.sim.rollout import EpisodeResult, EvalSettings
from recipes.lanes import MAIN_ALPHA, train_all
from recipes.metaworld_profiles import FULL, QUICK, Profile

TAU_SEED = 500_000  # the τ table picks τ* on layouts disjoint from the reported tables'


class Runner:
    """Evaluations of the pipeline, cached as ``evals/<name>/eval.json`` when resuming; their
    summaries are ``geco.sim.evaluate``'s, kept as they come."""

    def __init__(self, p: Profile, out: Path, pool: EvalPool | None, resume: bool) -> None:
        self.p, self.out, self.pool, self.resume = p, out, pool, resume
        self.summaries: dict[str, Summary] = {}
        self.episodes: dict[str, list[EpisodeResult]] = {}

    def ckpt(self, model: str) -> PlannerSpec:
        return PlannerSpec(str(self.out / "checkpoints" / model))

    def eval(
        self, name: str, model: str, episodes: int, max_steps: int, tau: float | None, seed: int = 0
    ) -> Summary:
        folder = self.out / "evals" / name
        cached = folder / "eval.json"
        if self.resume and cached.is_file():
            payload = json.loads(cached.read_text())
            results = [EpisodeResult(**e) for e in payload.pop("episodes")]
            summary = payload
        else:
            settings = EvalSettings(
                tasks=self.p.tasks,
                episodes=episodes,
                seed=seed,
                max_steps=max_steps,
                tolerance=tau,
                episode_steps=self.p.episode_steps,
                batch=self.p.batch,
                workers=self.p.workers,
            )
            summary, results = evaluate(self.ckpt(model), settings, desc=name, pool=self.pool)
            write_eval(folder, summary, results)
        self.summaries[name], self.episodes[name] = summary, results
        m = summary["mean"]
        print(
            f"{name}: success {m['success']:.3f}, mean NFE {m['mean_nfe']:.2f}, "
            f"{m['env_steps_per_second']:.0f} env steps/s",
            flush=True,
        )
        return summary


def choose_tau(p: Profile, runner: Runner) -> tuple[float, list[tuple[float, Summary]]]:
    """τ* = the largest τ whose mean success is within ``tau_slack`` of the best τ's."""
    rows = [
        (
            tau,
            runner.eval(
                f"tau{tau:g}-k{p.ablation_k}",
                "geco",
                p.ablation_episodes,
                p.ablation_k,
                tau,
                TAU_SEED,
            ),
        )
        for tau in p.taus
    ]
    best = max(s["mean"]["success"] for _, s in rows)
    # 1e-9: success rates are means of 0/1 outcomes, so equal ones may differ in the last bit.
    chosen = max(tau for tau, s in rows if s["mean"]["success"] >= best - p.tau_slack - 1e-9)
    return chosen, rows


def ood_settings_for(p: Profile, tau: float, progress: bool = True) -> CallDetectionSettings:
    """The §4.3 experiment of profile ``p`` at K_max ``p.ood_k`` and tolerance ``tau``."""
    return CallDetectionSettings(
        id_tasks=p.tasks,
        ood_tasks=p.ood_tasks,
        episodes=p.ood_episodes,
        calibration_episodes=p.ood_calibration_episodes,
        ood_episodes=p.ood_episodes,
        max_steps=p.ood_k,
        tolerance=tau,
        episode_steps=p.episode_steps,
        batch=p.batch,
        workers=p.workers,
        progress=progress,
    )


def _set_defaults(path: Path, tau: float, max_steps: int) -> None:
    """The served sampler defaults of the main checkpoint: τ* and the OOD experiment's K_max
    (so the thresholds calibrated there hold for a request that sets neither)."""
    cfg = load_config(path)
    cfg = replace_config(cfg, sampler={"tolerance": tau, "max_steps": max_steps})
    save_checkpoint(path, cfg, load_state_dict(path), model_card(cfg))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="smoke-test sizes (~1–2 min)")
    parser.add_argument("--out", default=None, help="output folder (default runs/metaworld-<mode>)")
    parser.add_argument("--resume", action="store_true", help="reuse finished stages in --out")
    parser.add_argument("--results-md", default=None, help="also write RESULTS.md here")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=JSON",
        help="override a profile field, e.g. --set train_steps=30000 --set 'taus=[1, 4]'",
    )
    args = parser.parse_args()
    p = override(QUICK if args.quick else FULL, args.set)
    # One torch thread per process everywhere: parallelism comes from processes (training lanes,
    # evaluation workers). Two threads per process ran 5x slower on the shared 2-core machine.
    torch.set_num_threads(1)
    out = Path(args.out or f"runs/metaworld-{p.name}")
    out.mkdir(parents=True, exist_ok=True)
    command = "python -m benchmarks.metaworld.run " + shlex.join(sys.argv[1:])
    started = time.perf_counter()
    timings: dict[str, Timing] = {}

    data = out / "data" / "train"
    if args.resume and (data / "dataset.json").is_file():
        stats: dict[str, Any] = {"seconds": 0.0, "steps_per_second": 0.0, "reused": True}
    else:
        stats = collect(p.tasks, p.demos, data, seed=0, workers=p.workers)
    timings["collect"] = Timing(stats["seconds"], f"{stats['steps_per_second']:.0f} env steps/s")

    t = time.perf_counter()
    trained = train_all(p, data, out, command)
    rates = ", ".join(f"{k} {v['ms_per_step']} ms/step" for k, v in trained.items())
    timings["train"] = Timing(time.perf_counter() - t, rates)

    pool = EvalPool(p.workers) if p.workers > 1 else None
    try:
        runner = Runner(p, out, pool, args.resume)
        t = time.perf_counter()
        tau, tau_rows = choose_tau(p, runner)
        _set_defaults(out / "checkpoints" / "geco", tau, p.ood_k)
        print(f"τ* = {tau:g}", flush=True)
        for n in p.rf_steps:
            runner.eval(f"rf-{n}", "rf", p.episodes, n, None)
        for k in p.k_max:
            runner.eval(f"geco-k{k}", "geco", p.episodes, k, tau)
        alpha_rows: list[tuple[float, Summary]] = []
        for alpha in p.alphas:
            name, k = f"geco-alpha{alpha:g}", p.ablation_k
            summary = (
                runner.summaries[f"geco-k{k}"]
                if alpha == MAIN_ALPHA
                else runner.eval(f"{name}-k{k}", name, p.ablation_episodes, k, tau)
            )
            alpha_rows.append((alpha, summary))
        timings["evaluate"] = Timing(time.perf_counter() - t, _rate(runner))

        t = time.perf_counter()
        ood_settings = ood_settings_for(p, tau)
        # As served (K_max 10, τ*): these thresholds go into the checkpoints. Then without
        # early exit (τ = 0, every call runs all K_max steps), the setting of the paper's table.
        ood = run_call_detection(
            runner.ckpt("geco"), runner.ckpt("rf"), ood_settings, pool, write_thresholds=True
        )
        write_call_detection(out / "ood", ood.to_json())
        no_exit = replace(ood_settings, tolerance=0.0)
        full = run_call_detection(runner.ckpt("geco"), None, no_exit, pool)
        write_call_detection(out / "ood-no-early-exit", full.to_json())
        timings["ood"] = Timing(time.perf_counter() - t)
    finally:
        if pool is not None:
            pool.close()

    t = time.perf_counter()
    plots = out / "plots"
    main_eval = f"geco-k{p.ablation_k}"
    nfe_along_rollouts(runner.episodes[main_eval], plots / "nfe_rollouts.png", 8, p.ablation_k)
    nfe_histogram(
        {
            f"GeCO K_max {k}": [n for e in runner.episodes[f"geco-k{k}"] for n in e.nfe]
            for k in p.k_max
        },
        plots / "nfe_histogram.png",
    )
    roc_curves(ood.to_json()["rows"], plots / "roc.png")
    roc_curves(full.to_json()["rows"], plots / "roc_no_early_exit.png")
    timings["plots"] = Timing(time.perf_counter() - t)
    timings["total"] = Timing(time.perf_counter() - started)

    tables = Tables(
        table1=[(f"RF, {n} steps", runner.summaries[f"rf-{n}"]) for n in p.rf_steps]
        + [(f"GeCO, K_max {k}", runner.summaries[f"geco-k{k}"]) for k in p.k_max],
        alpha=alpha_rows,
        tau=tau_rows,
    )
    # The card reports the evaluation at the checkpoint's served defaults (K_max = ood_k, τ*).
    served = f"geco-k{p.ood_k}" if p.ood_k in p.k_max else main_eval
    write_model_card(out / "checkpoints" / "geco", runner.summaries[served], ood, command)
    results = RunResults(command, tau, tables, ood, timings, trained)
    text = write_results(out, p, results, full, args.results_md)
    print(text)
    (out / "profile.json").write_text(json.dumps(asdict(p), indent=1) + "\n")


def override(p: Profile, items: list[str]) -> Profile:
    """``FIELD=VALUE`` pairs (VALUE as JSON, lists become tuples) applied to a profile."""
    known = {f.name for f in fields(Profile)}
    changes: dict[str, Any] = {}
    for item in items:
        key, _, raw = item.partition("=")
        if key not in known:
            raise SystemExit(f"--set {item!r}: unknown field; choose from {sorted(known)}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        changes[key] = tuple(value) if isinstance(value, list) else value
    return replace(p, **changes)


def _rate(runner: Runner) -> str:
    steps = sum(s["mean"]["env_steps"] for s in runner.summaries.values())
    seconds = sum(s["mean"]["wall_seconds"] for s in runner.summaries.values())
    return f"{steps / max(seconds, 1e-9):.0f} env steps/s over {len(runner.summaries)} evaluations"


if __name__ == "__main__":
    main()
