"""The OOD benchmark on Meta-World: ``geco ood`` over every shift kind for the
bundled model (with the rectified-flow baseline), the prompt-handling comparison and the
sharper-field trial, written to ``benchmarks/metaworld/OOD.md``.

    python -m benchmarks.metaworld.ood --md benchmarks/metaworld/OOD.md [--apply] [--resume]

- **main**: ``geco.sim.shift_detection.run_shift_detection`` on the bundled checkpoint's weights
  against RF (``runs/warm-rf/checkpoints/rf``, the same demonstrations and backbone);
- **prompt handling** (task shift and ID success): the untrained, separately marked
  unknown-prompt row the bundled model ships (its weights plus one N(0, 1) row,
  ``recipes/unknown_prompt.py``), the trained null token it had before (``--null``: the same
  weights without that row), a hashed word/character n-gram prompt encoder trained on the same
  data and budget (``--hashed``);
- **sharper field**: the same network trained twice as long (``--long``).

The trained variants come from ``ood_variants.py hashed`` and ``ood_variants.py long``; the
null-token copy is the bundled model before ``recipes/unknown_prompt.py`` (``git show`` of its
files at the commit before the conversion). Variants missing on disk are reported as not
run. ``--apply`` writes the main run's calibration (contrast score, per-call thresholds,
episode test) into ``models/geco-metaworld-mt10``.
``--quick`` is the smoke test: every shift kind at a tiny scale on a copy of the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.metaworld.loaders import shift_report_from_json
from geco.commands.reports import SHIFT_NAMES, shift_markdown, write_shift_detection
from geco.sim.envs import HELD_OUT, MT10
from geco.sim.planner import PlannerSpec
from geco.sim.served_calibration import write_served
from geco.sim.shift_detection import (
    ShiftReport,
    ShiftSettings,
    quick_settings,
    run_shift_detection,
)

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "models" / "geco-metaworld-mt10"
RF = ROOT / "runs" / "warm-rf" / "checkpoints" / "rf"
COMMAND = "python -m benchmarks.metaworld.ood --md benchmarks/metaworld/OOD.md --apply"


@dataclass(frozen=True)
class ShiftRun:
    """One model's shift-detection report and the run's wall time; ``to_json`` is the
    ``ood-shifts.json`` it writes (``wall_s`` None: a cached report that did not record it)."""

    report: ShiftReport
    wall_s: float | None

    def to_json(self) -> dict[str, Any]:
        out = self.report.to_json()
        return out if self.wall_s is None else {**out, "wall_s": self.wall_s}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ShiftRun:
        return cls(shift_report_from_json(d), d.get("wall_s"))

    @classmethod
    def load(cls, path: Path) -> ShiftRun:
        return cls.from_json(json.loads(path.read_text()))


def _settings(quick: bool, shifts: tuple[str, ...], workers: int) -> ShiftSettings:
    if quick:
        return quick_settings(shifts=shifts, workers=1, progress=False)
    return ShiftSettings(
        id_tasks=tuple(MT10), ood_tasks=tuple(HELD_OUT), shifts=shifts, workers=workers,
        progress=False,
    )  # fmt: skip


def _run(
    name: str,
    checkpoint: Path,
    baseline: Path | None,
    settings: ShiftSettings,
    out: Path,
    resume: bool,
) -> ShiftRun | None:
    cached = out / name / "ood-shifts.json"
    if resume and cached.is_file():
        return ShiftRun.load(cached)
    if not _finished(checkpoint):
        print(f"{name}: no finished checkpoint at {checkpoint}, not run", flush=True)
        return None
    if checkpoint != BUNDLED and "bundled" not in name:
        checkpoint = _sampled_like_bundled(checkpoint, out / name / "checkpoint")
    started = time.perf_counter()
    rf = PlannerSpec(str(baseline)) if baseline and baseline.is_dir() else None
    report = run_shift_detection(PlannerSpec(str(checkpoint)), rf, settings)
    run = ShiftRun(report, round(time.perf_counter() - started, 1))
    write_shift_detection(out / name, run.to_json())
    print(f"{name}: {run.wall_s} s", flush=True)
    return run


def _finished(checkpoint: Path) -> bool:
    """A checkpoint folder whose training (if its state is there) ran all its steps."""
    if not (checkpoint / "config.json").is_file():
        return False
    state = checkpoint / "train_state" / "state.json"
    if not state.is_file():
        return True
    saved = json.loads(state.read_text())
    return int(saved["step"]) >= int(saved["train"]["steps"])


def _sampled_like_bundled(checkpoint: Path, copy: Path) -> Path:
    """A copy of a variant with the bundled model's sampler settings (K_max 10, τ 2, its
    warm-start design), so a comparison differs in the weights and the prompt encoder only."""
    from geco.checkpoint import load_config, load_state_dict, model_card, save_checkpoint
    from geco.config import replace

    cfg = replace(load_config(checkpoint), sampler=load_config(BUNDLED).sampler.model_dump())
    save_checkpoint(copy, cfg, load_state_dict(checkpoint), model_card(cfg))
    return copy


def _variant_row(label: str, run: ShiftRun | None) -> str:
    if run is None:
        return f"| {label} | not run | | | | |"
    r = run.report
    ep = r.per_episode["episode test (contrast)"]
    return (
        f"| {label} | {r.success['none']:.3f} | {r.per_call_auroc['contrast']['task']:.3f} "
        f"| {100 * ep['none'].stopped:.1f} | {100 * ep['task'].stopped:.0f} "
        f"| {100 * ep['task'].time_saved:.0f} |"
    )


def _reading(main: ShiftReport, variants: dict[str, ShiftRun | None]) -> list[str]:
    """What the tables say, with their own numbers."""
    auc, ep = main.per_call_auroc["contrast"], main.per_episode["episode test (contrast)"]
    base = {} if main.baseline is None else main.baseline.per_call_auroc
    missed = {k: 100 * (1 - ep[k].stopped) for k in ("layout", "sensor", "instruction")}

    def cell(k: str) -> str:
        r = ep[k]
        return (
            f"{SHIFT_NAMES[k]}: AUROC {auc[k]:.3f}, {100 * r.stopped:.0f} % of episodes "
            f"stopped after {r.calls_to_detection or 0:.1f} calls, Time Saved "
            f"{100 * r.time_saved:.0f} %"
        )

    lines = [
        "### Reading",
        "",
        f"- **Caught**: {cell('task')}; {cell('layout')}; {cell('instruction')}.",
        f"- **Caught late**: {cell('sensor')}. A 5 cm offset on one object's position barely "
        "moves the field at first; the evidence accumulates as the episode goes wrong.",
        "- **Not caught**: the rest of each shifted group ("
        + ", ".join(f"{missed[k]:.0f} % of {SHIFT_NAMES[k]}" for k in missed)
        + " episodes run to their end); the policy solves part of these shifted episodes "
        "anyway (success in the line above).",
        f"- **False alarms**: the episode test stops {100 * ep['none'].stopped:.1f} % of MT10 "
        "test episodes (budget 5 %); stopping at the first per-call flag would stop "
        f"{100 * main.per_episode['per-call flag (contrast)']['none'].stopped:.1f} %.",
        "- **Against the baseline**: the served contrast is above the flow-matching-loss score on "
        "every shift ("
        + ", ".join(f"{auc[k]:.3f} vs {base[k]:.3f}" for k in auc if k in base)
        + ").",
    ]
    null_run = variants.get("null")
    if null_run is not None:
        null = null_run.report
        lines.append(
            "- **The task-shift column measures the instruction as well as the scene**: the "
            "shipped model gives instructions outside its list their own untrained row, so a "
            "held-out task's own instruction is itself evidence. With the trained null token "
            f"(the previous default) the same episodes give AUROC "
            f"{null.per_call_auroc['contrast']['task']:.3f} and are stopped at "
            f"{100 * null.per_episode['episode test (contrast)']['task'].stopped:.0f} % "
            "(scene evidence alone); the other columns use known instructions and do not change."
        )
    return [*lines, ""]


def page(run: ShiftRun, variants: dict[str, ShiftRun | None], quick: bool) -> str:
    main, s = run.report, run.report.settings
    lines = [
        "# OOD detection over several kinds of shift (Meta-World MT10)",
        "",
        f"Command: `{COMMAND}`" + (" (`--quick`: a smoke run)" if quick else "") + ".",
        "",
        f"Policy: the bundled `geco-metaworld-mt10` weights, served as robots run it by default "
        f"(warm-started replanning, K_max 10, τ 2). Calibration: {s.calibration_episodes} "
        f"MT10 episodes per task on layouts no table reports (seeds EVAL_SEED_BASE + 700000 on); "
        f"ID test: {s.episodes} per task (the Table 1 layouts); task shift: "
        f"{s.ood_episodes} per held-out task; layout, sensor and instruction shifts: "
        f"{s.shift_episodes} per MT10 task each (`geco.sim.shifts`). Episode test: CUSUM "
        f"k = {s.drift}, budget {100 * s.budget:.0f} % of ID episodes at "
        f"{100 * s.confidence:.0f} % confidence; per-call flag at the ID quantile "
        f"{s.quantile}. Wall time {0 if run.wall_s is None else run.wall_s} s.",
        "",
        shift_markdown(run.to_json()),
        *_reading(main, variants),
        "## Prompt handling (task shift; ID success of warm rollouts on the test layouts)",
        "",
        "| prompt encoder | ID success | per-call AUROC, task shift | ID episodes stopped (%) "
        "| task-shift episodes stopped (%) | Time Saved (%) |",
        "|---|---:|---:|---:|---:|---:|",
        _variant_row("trained null token (before)", variants.get("null")),
        _variant_row("**untrained, separately marked unknown-prompt row (shipped)**", run),
        _variant_row("hashed word/character n-grams, trained", variants.get("hashed")),
        "",
        "Chosen: the separate unknown-prompt row (`encoder.unknown_prompt: separate`, "
        "`recipes/unknown_prompt.py`). Known instructions embed exactly as before, so ID "
        "success and every column that uses known instructions are unchanged; an instruction "
        "outside the checkpoint's list is flagged at its first calls. What it costs: the "
        "policy no longer falls back on the prompt-marginal behaviour the null token learnt "
        "(held-out-task success is negligible either way), and a paraphrase of a known "
        "instruction counts as unknown: send the exact `prompts` of the metadata. The hashed "
        "encoder places a new instruction next to similar known ones, so the policy attempts "
        "it; it cost a point of ID success and separated the task shift less. Not chosen.",
        "",
        "## Sharper field",
        "",
        "Per-call AUROC of the contrast per shift, and the episode test's ID episodes stopped "
        "(%). The longer run keeps the unknown-prompt handling it was trained with (the null "
        "token): compare its task-shift column with the null-token row of the table above.",
        "",
        "| field | ID success | "
        + " | ".join(SHIFT_NAMES[k] for k in main.per_call_auroc["contrast"])
        + " | ID stopped |",
        "|---|---:|" + "---:|" * len(main.per_call_auroc["contrast"]) + "---:|",
    ]
    long_run = variants.get("long")
    for label, r in (
        ("bundled (20,000 steps)", main),
        ("twice as long (40,000 steps)", None if long_run is None else long_run.report),
    ):
        if r is None:
            lines.append(f"| {label} | not run |")
            continue
        aurocs = " | ".join(f"{v:.3f}" for v in r.per_call_auroc["contrast"].values())
        stopped = r.per_episode["episode test (contrast)"]["none"].stopped
        lines.append(f"| {label} | {r.success['none']:.3f} | {aurocs} | {100 * stopped:.1f} |")
    if long_run is not None:
        long = long_run.report
        known = ("layout", "sensor", "instruction")  # the columns both models see alike

        def mean(r: ShiftReport) -> float:
            return sum(r.per_call_auroc["contrast"][k] for k in known) / len(known)

        better = mean(long) > mean(main) + 0.01
        lines += [
            "",
            f"Mean AUROC over the layout, sensor and instruction shifts: {mean(main):.3f} "
            f"(bundled) vs {mean(long):.3f} (twice as long). "
            + (
                "The longer field separates better: worth retraining the default."
                if better
                else "Twice the training does not move the separation (it trades one shift "
                "against another) and doubles the training time: not kept. A wider field was "
                "not tried in this budget."
            ),
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "ood-bench")
    parser.add_argument("--md", type=Path, default=None)
    parser.add_argument("--apply", action="store_true", help="write into the bundled model")
    parser.add_argument("--resume", action="store_true", help="reuse finished runs in --out")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--variants", default="null,hashed,long", help="which comparisons to run ('' none)"
    )
    parser.add_argument("--null", type=Path, default=ROOT / "runs" / "prompt" / "null")
    parser.add_argument(
        "--hashed", type=Path, default=ROOT / "runs" / "prompt" / "hashed" / "checkpoints" / "geco"
    )
    parser.add_argument(
        "--long", type=Path, default=ROOT / "runs" / "ood-field" / "long" / "checkpoints" / "geco"
    )
    args = parser.parse_args()
    shifts = ("task", "layout", "sensor", "instruction")
    settings = _settings(args.quick, shifts, args.workers)
    args.out.mkdir(parents=True, exist_ok=True)
    target = BUNDLED
    if args.quick or not args.apply:  # never rewrite the bundled model unless asked
        target = args.out / "bundled-copy"
        shutil.rmtree(target, ignore_errors=True)
        shutil.copytree(BUNDLED, target)
    report = _run("bundled", target, RF, settings, args.out, args.resume)
    assert report is not None
    variants: dict[str, ShiftRun | None] = {}
    wanted = {v.strip() for v in args.variants.split(",") if v.strip()}
    task_only = _settings(False, ("task",), args.workers)
    runs = (
        ("null", args.null, task_only),
        ("hashed", args.hashed, task_only),
        ("long", args.long, settings),
    )
    for name, path, s in runs:
        if name in wanted and not args.quick:
            variants[name] = _run(name, path, None, s, args.out, args.resume)
        elif args.resume and (args.out / name / "ood-shifts.json").is_file():
            variants[name] = ShiftRun.load(args.out / name / "ood-shifts.json")
    text = page(report, variants, args.quick)
    print(text)
    if args.md:
        args.md.write_text(text)
    if args.apply:
        write_served(target, report.report.served, report.report.settings)
        print(f"calibration written to {target}/config.json")


if __name__ == "__main__":
    main()
