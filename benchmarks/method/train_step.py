"""Time one training step (forward, backward, AdamW, EMA) per field network on this machine.

A Meta-World-shaped problem: 39-D state + prompt, chunks of 16 × 4, global batch 256.
Writes JSON and a markdown table. Usage: ``python -m benchmarks.method.train_step [--out DIR]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from geco.config import DiT1dConfig, MLPConfig, ObservationFeature, UNet1dConfig
from geco.data import DatasetWriter, EpisodeDataset
from geco.recipe import config_for_dataset
from geco.training import TrainConfig, Trainer

NETWORKS = {
    "mlp (512x3)": MLPConfig(),
    "unet1d (64,128)": UNet1dConfig(),
    "dit1d (128, 4 heads, depth 2)": DiT1dConfig(),
    "dit1d paper scale (384, 6 heads, depth 12)": DiT1dConfig(d_model=384, n_heads=6, depth=12),
}


def _dataset(folder: Path) -> EpisodeDataset:
    rng = np.random.default_rng(0)
    features = [
        ObservationFeature(key="observation/state", kind="state", dtype="float32", shape=(39,)),
        ObservationFeature(key="prompt", kind="prompt", dtype="string", shape=()),
    ]
    writer = DatasetWriter(features, action_dim=4)
    for episode in range(20):
        writer.add_episode(
            {
                "observation/state": rng.normal(size=(100, 39)).astype(np.float32),
                "prompt": f"task {episode % 10}",
            },
            rng.uniform(-1, 1, size=(100, 4)).astype(np.float32),
        )
    return EpisodeDataset(writer.save(folder))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="benchmarks/method/results")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per network")
    parser.add_argument("--batch-size", type=int, default=256)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        dataset = _dataset(Path(tmp) / "data")
        for name, network in NETWORKS.items():
            cfg = config_for_dataset(dataset, network=network, horizon=16, steps_per_call=8)
            train = TrainConfig(steps=args.steps + 3, batch_size=args.batch_size, progress=False)
            trainer = Trainer(cfg, train, dataset, Path(tmp) / "ckpt")
            for step in range(1 if getattr(network, "depth", 0) >= 12 else 3):  # warm-up
                trainer.train_step(step)
            times = []
            paper_scale = getattr(network, "depth", 0) >= 12  # seconds per step on 2 cores
            timed = min(args.steps, 3) if paper_scale else args.steps
            for step in range(3, 3 + timed):
                start = time.perf_counter()
                trainer.train_step(step)
                times.append((time.perf_counter() - start) * 1e3)
            params = sum(p.numel() for p in trainer.model.parameters())
            rows.append(
                {
                    "network": name,
                    "parameters": params,
                    "median_ms": round(statistics.median(times), 2),
                    "p90_ms": round(float(np.percentile(times, 90)), 2),
                }
            )
            print(rows[-1], flush=True)
    info = {
        "batch_size": args.batch_size,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "rows": rows,
    }
    (out / "train_step.json").write_text(json.dumps(info, indent=2) + "\n")
    table = ["| network | parameters | median ms/step | p90 ms/step |", "|---|---:|---:|---:|"]
    table += [
        f"| {r['network']} | {r['parameters']:,} | {r['median_ms']} | {r['p90_ms']} |" for r in rows
    ]
    (out / "train_step.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))


if __name__ == "__main__":
    main()
