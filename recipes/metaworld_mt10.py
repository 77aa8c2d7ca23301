"""Rebuild the weights and served defaults of ``models/geco-metaworld-mt10`` from scratch.

    python -m recipes.metaworld_mt10 [--run-dir runs/mt10] [--target models/geco-metaworld-mt10]
    python -m recipes.metaworld_mt10 --quick --run-dir /tmp/mt10 --target /tmp/mt10-model

Stages, each skipped when its output is already in ``--run-dir``:

1. ``data``: 50 successful scripted-expert demonstrations per MT10 task (seed 0);
2. ``field``: the 20,000-step GeCO field (α 0.8) on them (``recipes.lanes``);
3. ``unknown``: its unknown-prompt row (``recipes.unknown_prompt``);
4. ``finetune``: 4,000 warm-start fine-tuning steps, half of each batch on warm-start iterates
   (``geco finetune --warm-fraction 0.5``);
5. ``defaults``: the served sampler (:data:`SAMPLER`) and warm-start (:data:`WARM_START`)
   defaults, then the checkpoint copied to ``--target``, keeping the card already there.

The OOD calibration follows (``make model-geco-metaworld-mt10`` runs it): the per-call
contrast score and thresholds (``python -m benchmarks.metaworld.ood --apply``, OOD.md) and the
episode test (``python -m recipes.episode_calibration --write``). ``--quick``: every stage at
a tiny size (two tasks, a few hundred steps), for checking the wiring.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from geco.checkpoint import load_config, load_state_dict, model_card, save_checkpoint
from geco.cli import main as geco
from geco.config import replace as replace_config
from recipes.lanes import train_all
from recipes.metaworld_profiles import FULL, QUICK, Profile
from recipes.unknown_prompt import convert

#: Chosen in ``benchmarks/metaworld/INVESTIGATION.md`` (K_max 10, τ 2 on cold calls).
SAMPLER: dict[str, Any] = {"max_steps": 10, "tolerance": 2.0}
#: Chosen in ``benchmarks/metaworld/WARM.md`` (the design section: initial iterate, secant
#: steps, soft overlap, K_max 2 on warm calls, a 3-step probe row); the contrast score and its
#: thresholds (``ood``) are calibrated afterwards, so they are not set here.
WARM_START: dict[str, Any] = {
    "extension": "repeat",
    "offset": 1,
    "step_sizes": None,
    "secant": [0.02, 0.25],
    "overlap": "soft",
    "soft_weight": 20.0,
    "hold": "output",
    "max_steps": 2,
    "tolerance": None,
    "rf_start_time": 0.4,
    "ood_score": "contrast",
    "probe": {"max_steps": 3, "tolerance": 0.0},
}
#: ``geco finetune`` flags of the bundled weights.
FINETUNE = {"steps": 4000, "lr": 1e-4, "warmup_steps": 100, "save_every": 1000}
WARM_FRACTION = 0.5


def stage_data(p: Profile, run: Path) -> Path:
    from geco.sim.collect import collect

    data = run / "data" / "train"
    if not (data / "dataset.json").is_file():
        collect(p.tasks, p.demos, data, seed=0, workers=p.workers)
    return data


def stage_field(p: Profile, data: Path, run: Path, command: str) -> Path:
    train_all(replace(p, alphas=(0.8,)), data, run, command, only={"geco"})
    return run / "checkpoints" / "geco"


def stage_unknown(field: Path) -> None:
    if load_config(field).encoder.unknown_prompt != "separate":
        convert(field, field)


def stage_finetune(p: Profile, field: Path, data: Path, run: Path) -> Path:
    out = run / "finetuned"
    if (out / "model.safetensors").is_file():
        return out
    steps = FINETUNE["steps"] if p is FULL else max(p.train_steps // 5, 10)
    argv = [
        "finetune", "--from", str(field), "--data", str(data), "--output", str(out),
        "--steps", str(steps), "--lr", str(FINETUNE["lr"]),
        "--warmup-steps", str(min(FINETUNE["warmup_steps"], steps // 2)),
        "--save-every", str(min(FINETUNE["save_every"], steps)),
        "--warm-fraction", str(WARM_FRACTION),
    ]  # fmt: skip
    code = geco(argv)
    if code:
        raise SystemExit(f"geco {shlex.join(argv)}: exit {code}")
    return out


def stage_defaults(source: Path, target: Path) -> Path:
    """The served defaults into ``source``'s config, then the checkpoint to ``target``, whose
    card (written from the benchmarks' figures) is kept when there is one."""
    cfg = load_config(source)
    cfg = replace_config(cfg, sampler={**SAMPLER, "warm_start": WARM_START})
    card = target / "README.md"
    text = card.read_text() if card.is_file() else model_card(cfg)
    return save_checkpoint(target, cfg, load_state_dict(source), text)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run-dir", type=Path, default=Path("runs/mt10"))
    parser.add_argument("--target", type=Path, default=Path("models/geco-metaworld-mt10"))
    parser.add_argument("--quick", action="store_true", help="every stage at a tiny size")
    args = parser.parse_args(argv)
    p = QUICK if args.quick else FULL
    command = shlex.join(["python", "-m", "recipes.metaworld_mt10", *(argv or sys.argv[1:])])
    args.run_dir.mkdir(parents=True, exist_ok=True)
    data = stage_data(p, args.run_dir)
    field = stage_field(p, data, args.run_dir, command)
    stage_unknown(field)
    tuned = stage_finetune(p, field, data, args.run_dir)
    print(f"built {stage_defaults(tuned, args.target)}")


if __name__ == "__main__":
    main()
