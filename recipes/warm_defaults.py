"""Write a warm-start design that ``benchmarks.metaworld.warm`` measured into a checkpoint.

    python -m recipes.warm_defaults runs/metaworld-warm/results.json models/geco-metaworld-mt10

Reads the run's ``design`` (the chosen warm-start sub-config, its warm-call budget, the probe
and its calibrated thresholds) and writes it as ``sampler.warm_start`` of the checkpoint's
``config.json``; the weights and the model card are not touched.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from geco.checkpoint import load_config
from geco.config import GeCOConfig
from geco.config import replace as replace_config

#: Every design row spells out the whole warm-start sub-config, so a row depends neither on the
#: checkpoint's own nor on the library's defaults.
NEUTRAL: dict[str, Any] = {
    "extension": "repeat",
    "offset": 0,
    "step_sizes": None,
    "secant": None,
    "overlap": "free",
    "soft_weight": 10.0,
    "hold": "frozen",
    "rf_start_time": 0.6,
    "ood_score": "first_residual",
    "ood": None,
    "probe": {"max_steps": 5, "tolerance": 0.0},
    "max_steps": None,
    "tolerance": None,
}


def served_warm_start(d: dict[str, Any], probe: bool = False) -> dict[str, Any]:
    """The warm-start sub-config the design chose, with its OOD score and thresholds
    (``probe``: the probe-row design instead, uncalibrated unless it is the chosen one)."""
    kind = "probe" if probe else d["ood_score"]
    k, tol = d["warm_budget"]  # the chosen warm-call budget becomes the served default
    return {
        **NEUTRAL,
        **d["warm_start"],
        "rf_start_time": d["rf_start_time"],
        "ood_score": kind,
        "ood": d["warm_ood"] if kind == d["ood_score"] else None,
        "probe": {"max_steps": d["probe_budget"], "tolerance": 0.0},
        "max_steps": k,
        "tolerance": tol,
    }


def apply(design: dict[str, Any], checkpoint: Path) -> None:
    """The chosen warm-start defaults and probe thresholds into ``config.json`` (only)."""
    cfg = load_config(checkpoint)
    cfg = replace_config(cfg, sampler={"warm_start": served_warm_start(design)})
    GeCOConfig.model_validate_json(cfg.model_dump_json())
    (checkpoint / "config.json").write_text(cfg.model_dump_json(indent=2) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, help="results.json of a warm-start benchmark run")
    parser.add_argument("checkpoint", type=Path, help="the checkpoint folder to write")
    args = parser.parse_args(argv)
    design = json.loads(args.results.read_text())["design"]
    apply(design, args.checkpoint)
    print(f"{args.checkpoint / 'config.json'}: sampler.warm_start written")


if __name__ == "__main__":
    main()
