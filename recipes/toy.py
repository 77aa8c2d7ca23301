"""Rebuild ``models/toy-multimodal`` from scratch (about a minute on 2 cores).

    python -m recipes.toy [--run-dir runs/demo] [--target models/toy-multimodal]

Toy data (seed 0 for training, seed 1 for the held-out calibration set), a 1,500-step field
(training seed 0), its OOD calibration, a smoke inference, then the checkpoint's
``config.json``, weights and card copied to ``--target`` with a "Rebuild" section.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from geco.cli import main as geco

NAME = "toy-multimodal"
#: ``geco train`` flags of the bundled toy model.
TRAIN_FLAGS = [
    "--name", NAME, "--horizon", "8", "--steps-per-call", "4", "--steps", "1500",
    "--lr", "1e-3", "--ema-decay", "0.99", "--embed-dim", "32",
    "--network-config", '{"hidden_dim": 128, "depth": 2}',
]  # fmt: skip
SHIPPED = ("config.json", "model.safetensors", "README.md")
REBUILD = "\n## Rebuild\n\n`make toy-model` (toy data seeds 0 and 1, training seed 0).\n"


def _run(*argv: str) -> None:
    code = geco(list(argv))
    if code:
        raise SystemExit(f"geco {' '.join(argv)}: exit {code}")


def build(run_dir: Path, target: Path) -> Path:
    data, heldout, trained = run_dir / "data", run_dir / "heldout", run_dir / NAME
    _run("toy-data", "--output", str(data), "--prompt", "--seed", "0")
    _run("toy-data", "--output", str(heldout), "--prompt", "--episodes-per-label", "16",
         "--seed", "1")  # fmt: skip
    _run("train", "--data", str(data), "--output", str(trained), *TRAIN_FLAGS)
    _run("calibrate", str(trained), "--data", str(heldout))
    _run("infer", str(trained), "--data", str(heldout), "--calls", "8")
    shutil.rmtree(target, ignore_errors=True)
    target.mkdir(parents=True)
    for name in SHIPPED:
        shutil.copy2(trained / name, target / name)
    with open(target / "README.md", "a") as card:
        card.write(REBUILD)
    return target


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run-dir", type=Path, default=Path("runs/demo"))
    parser.add_argument("--target", type=Path, default=Path("models") / NAME)
    args = parser.parse_args(argv)
    print(f"built {build(args.run_dir, args.target)}")


if __name__ == "__main__":
    main()
