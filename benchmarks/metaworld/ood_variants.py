"""Train the comparison models of the OOD benchmark (``ood.py``) on the bundled model's
demonstrations and recipe (``lanes.py``'s "geco" lane, profile FULL), one change each:

    python -m benchmarks.metaworld.ood_variants hashed   # prompt_encoder="hashed", 20,000 steps
    python -m benchmarks.metaworld.ood_variants long     # the same field, 40,000 steps

``--data``: the demonstrations (default ``runs/warm-rf/data/train``, ``warm.py --train-rf``'s
recollection of the bundled model's, normalisation identical); the checkpoints go where
``ood.py`` looks for them (``runs/prompt/hashed/...``, ``runs/ood-field/long/...``). One torch
thread each: run both side by side on two cores (about 40 and 65 minutes on a loaded machine).
"""

from __future__ import annotations

import argparse
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

OUTPUT = {
    "hashed": ROOT / "runs" / "prompt" / "hashed" / "checkpoints" / "geco",
    "long": ROOT / "runs" / "ood-field" / "long" / "checkpoints" / "geco",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("variant", choices=sorted(OUTPUT))
    parser.add_argument("--data", type=Path, default=ROOT / "runs" / "warm-rf" / "data" / "train")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from geco.config import EncoderConfig, MLPConfig, ObjectiveConfig, replace
    from geco.data import EpisodeDataset
    from geco.recipe import config_for_dataset
    from geco.training import TrainConfig
    from recipes.lanes import MAIN_ALPHA, _train_job
    from recipes.metaworld_profiles import FULL

    p = FULL
    hashed = args.variant == "hashed"
    steps = p.train_steps * (1 if hashed else 2)
    encoder = EncoderConfig(embed_dim=p.embed_dim, prompt_encoder="hashed" if hashed else "table")
    cfg = config_for_dataset(
        EpisodeDataset(args.data),
        network=MLPConfig(**p.network, time_conditioning=False),
        objective=ObjectiveConfig(alpha=MAIN_ALPHA),
        encoder=encoder,
        name=f"{p.model_name}-{args.variant}",
    )
    command = f"python -m benchmarks.metaworld.ood_variants {args.variant}"
    cfg = replace(cfg, provenance={"command": command, "model": "geco", "variant": args.variant})
    train = TrainConfig(
        steps=steps,
        batch_size=p.batch_size,
        lr=p.lr,
        warmup_steps=p.warmup_steps,
        ema_decay=p.ema_decay,
        save_every=max(steps // 4, 1),
        progress=True,
    )
    job = {
        "name": "geco",
        "config": cfg.model_dump_json(),
        "train": train.model_dump_json(),
        "data": str(args.data),
        "output": str(OUTPUT[args.variant]),
        "threads": 1,
    }
    print(_train_job(job), flush=True)


if __name__ == "__main__":
    main()
