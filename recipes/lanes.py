"""Training the benchmark's models: GeCO (α = 0.8), rectified flow and the α-ablation fields.

All share data, backbone and budget. With several lanes each model trains in its own spawned
process with one torch thread (two lanes use both cores); a finished checkpoint is reused.
"""

from __future__ import annotations

import json
import time
from collections.abc import Collection
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import torch

from geco.checkpoint import load_config
from geco.config import EncoderConfig, GeCOConfig, MLPConfig, ObjectiveConfig, replace
from geco.data import EpisodeDataset
from geco.recipe import config_for_dataset
from geco.training import STATE_DIR, TrainConfig, Trainer
from recipes.metaworld_profiles import Profile

MAIN_ALPHA = 0.8


def _train_job(job: dict[str, Any]) -> dict[str, Any]:
    """Train one model (run in a lane process, or in-process for one lane)."""
    torch.set_num_threads(job["threads"])
    cfg = GeCOConfig.model_validate_json(job["config"])
    train = TrainConfig.model_validate_json(job["train"])
    output = Path(job["output"])
    if (output / "config.json").is_file():
        saved = load_config(output)
        same = ("network", "objective", "encoder", "action", "normalization")
        if any(getattr(saved, k) != getattr(cfg, k) for k in same):
            raise SystemExit(f"{output} holds a different model; use another --out")
        if saved.provenance.get("steps") == train.steps:
            return {"name": job["name"], "seconds": 0.0, "ms_per_step": None, "reused": True}
    started = time.perf_counter()
    trainer = Trainer(cfg, train, EpisodeDataset(job["data"]), output)
    state = output / STATE_DIR / "state.json"
    first = json.loads(state.read_text())["step"] if state.is_file() else 0
    trainer.run(resume=state.is_file())
    seconds = time.perf_counter() - started
    steps = max(trainer.step - first, 1)
    return {
        "name": job["name"],
        "seconds": round(seconds, 1),
        "ms_per_step": round(1e3 * seconds / steps, 2),
    }


def _models(p: Profile) -> dict[str, ObjectiveConfig]:
    models = {"rf": ObjectiveConfig(kind="rf"), "geco": ObjectiveConfig(alpha=MAIN_ALPHA)}
    for alpha in p.alphas:
        if alpha != MAIN_ALPHA:
            models[f"geco-alpha{alpha:g}"] = ObjectiveConfig(alpha=alpha)
    return models


def train_all(
    p: Profile, data: Path, out: Path, command: str, only: Collection[str] | None = None
) -> dict[str, Any]:
    """Train every model of ``p`` (or those named in ``only``) into ``out/checkpoints``."""
    dataset = EpisodeDataset(data)
    jobs = []
    for name, objective in _models(p).items():
        if only is not None and name not in only:
            continue
        rf = objective.kind == "rf"
        cfg = config_for_dataset(
            dataset,
            network=MLPConfig(**p.network, time_conditioning=rf),
            objective=objective,
            encoder=EncoderConfig(embed_dim=p.embed_dim),
            name=p.model_name if name == "geco" else f"{p.model_name}-{name}",
        )
        cfg = replace(cfg, provenance={"command": command, "model": name})
        train = TrainConfig(
            steps=p.train_steps,
            batch_size=p.batch_size,
            lr=p.lr,
            warmup_steps=p.warmup_steps,
            ema_decay=p.ema_decay,
            save_every=max(p.train_steps // 4, 1),
            progress=p.workers == 1,
        )
        jobs.append(
            {
                "name": name,
                "config": cfg.model_dump_json(),
                "train": train.model_dump_json(),
                "data": str(data),
                "output": str(out / "checkpoints" / name),
                "threads": 1,
            }
        )
    if p.workers == 1 or len(jobs) == 1:
        results = [_train_job(job) for job in jobs]
    else:
        with ProcessPoolExecutor(p.workers, mp_context=get_context("spawn")) as lanes:
            results = list(lanes.map(_train_job, jobs))
    for r in results:
        print(f"trained {r['name']}: {r['seconds']} s, {r['ms_per_step']} ms/step", flush=True)
    return {r["name"]: r for r in results}
