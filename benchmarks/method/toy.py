"""The method on the toy multimodal task: mode accuracy, NFE, OOD separation, α ablation.

Trains GeCO fields for several truncation onsets α (the paper's appendix value 0.1, its
ablation's best 0.8, and 1.0 = no truncation) and the rectified-flow baseline on the same MLP
backbone, then plans on in-distribution labels and on shifted conditions. Writes JSON and a
markdown table. Usage: ``python -m benchmarks.method.toy [--out DIR] [--steps N]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from geco.config import EncoderConfig, MLPConfig, ObjectiveConfig
from geco.data import EpisodeDataset
from geco.ood import auroc
from geco.policy import GeCOPolicy, PolicyRequest
from geco.recipe import config_for_dataset
from geco.toy import STATE_KEY, label_modes, label_state, make_toy_dataset
from geco.training import TrainConfig, Trainer

LABELS, HORIZON, CALLS = 3, 8, 300


def _evaluate(policy: GeCOPolicy) -> dict[str, float]:
    labels = [i % LABELS for i in range(CALLS)]
    in_dist = policy.infer(
        [
            PolicyRequest({STATE_KEY: label_state(lab, LABELS)}, seed=i)
            for i, lab in enumerate(labels)
        ]
    )
    hits = []
    for label, out in zip(labels, in_dist, strict=True):
        modes = label_modes(label, LABELS)
        worst = np.linalg.norm(out.actions[:, None] - modes[None], axis=-1).max(axis=0)
        hits.append(worst.min() < 0.1)
    rng = np.random.default_rng(0)
    shifted = 3.0 * rng.normal(size=(CALLS, 2)).astype(np.float32) + 3.0
    out_dist = policy.infer(
        [PolicyRequest({STATE_KEY: s}, seed=10_000 + i) for i, s in enumerate(shifted)]
    )
    return {
        "mode_accuracy": float(np.mean(hits)),
        "mean_nfe": float(np.mean([o.nfe for o in in_dist])),
        "converged": float(np.mean([o.converged for o in in_dist])),
        "id_score_median": float(np.median([o.ood_score for o in in_dist])),
        "ood_score_median": float(np.median([o.ood_score for o in out_dist])),
        "auroc": auroc([o.ood_score for o in in_dist], [o.ood_score for o in out_dist]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", default="benchmarks/method/results")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seeds", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(2)
    variants = [
        ("GeCO α=0.1", ObjectiveConfig(alpha=0.1)),
        ("GeCO α=0.8 (default)", ObjectiveConfig(alpha=0.8)),
        ("GeCO α=1.0 (no truncation)", ObjectiveConfig(alpha=1.0)),
        ("rectified flow, 10 Euler steps", ObjectiveConfig(kind="rf")),
    ]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data = make_toy_dataset(
            Path(tmp) / "data", episodes_per_label=32, num_labels=LABELS, episode_length=HORIZON
        )
        dataset = EpisodeDataset(data)
        for name, objective in variants:
            per_seed = []
            for seed in range(args.seeds):
                cfg = config_for_dataset(
                    dataset,
                    network=MLPConfig(
                        hidden_dim=128, depth=2, time_conditioning=objective.kind == "rf"
                    ),
                    objective=objective,
                    encoder=EncoderConfig(embed_dim=32),
                    horizon=HORIZON,
                    steps_per_call=HORIZON // 2,
                )
                train = TrainConfig(
                    steps=args.steps,
                    batch_size=256,
                    lr=1e-3,
                    warmup_steps=50,
                    ema_decay=0.99,
                    seed=seed,
                    progress=False,
                    save_every=100_000,
                )
                folder = Path(tmp) / f"{len(rows)}-{seed}"
                Trainer(cfg, train, dataset, folder).run()
                per_seed.append(_evaluate(GeCOPolicy.from_checkpoint(folder)))
            row = {"variant": name} | {
                k: round(float(np.mean([r[k] for r in per_seed])), 3) for k in per_seed[0]
            }
            rows.append(row)
            print(row, flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "toy.json").write_text(
        json.dumps({"steps": args.steps, "seeds": args.seeds, "rows": rows}, indent=2) + "\n"
    )
    head = (
        "| variant | mode accuracy | mean NFE (K_max 30) | converged | ID score "
        "| shifted score | AUROC |"
    )
    table = [head, "|---|---:|---:|---:|---:|---:|---:|"]
    table += [
        f"| {r['variant']} | {r['mode_accuracy']} | {r['mean_nfe']} | {r['converged']} | "
        f"{r['id_score_median']} | {r['ood_score_median']} | {r['auroc']} |"
        for r in rows
    ]
    (out / "toy.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))


if __name__ == "__main__":
    main()
