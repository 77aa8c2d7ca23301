"""The Meta-World benchmark from a LeRobot-format copy of its demonstrations.

    python -m benchmarks.metaworld.from_lerobot [--quick] [--out DIR] [--data DIR] [--no-eval]

1. collect the benchmark's demonstrations (``run.py``'s: the profile's tasks and demos, layout
   seed 0) in our format, or reuse ``--data``;
2. copy them to a LeRobot v3.0 dataset (``geco.lerobot.writer``: ``observation.state``,
   ``action``, the prompt as the task; ``geco collect --format lerobot`` writes the same from the
   simulator, and with ``--cameras`` rendered frames too);
3. time reading (parquet) and decoding (mp4) the copy through ``geco.data.EpisodeDataset`` and
   check that it holds exactly the frames of the original (so training on it is training on the
   same frames: same normalisation, same batches, same loss);
4. where ``.venv-lerobot`` exists (``make lerobot-venv``), open the copy with LeRobot's own
   ``LeRobotDataset`` and compare its frames with ours (``lerobot_check.py``);
5. train ``--compare-steps`` steps of the profile's recipe on the original and on the copy, and
   compare the normalisation, the losses and the weights (all must be identical);
6. train the main GeCO model of the profile on the copy (``lanes.py``'s recipe, the bundled
   checkpoint's for the full profile: 20 000 steps, about 40 minutes on 2 cores) and evaluate
   it as Table 1 does (the bundled model's K_max 10 and τ 2, the profile's episodes per task), next
   to the bundled checkpoint (full) on the same layouts.

Writes ``OUT/lerobot.json`` and prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geco.commands.reports import write_eval
from geco.config import EncoderConfig, MLPConfig, ObjectiveConfig
from geco.data import EpisodeDataset
from geco.lerobot.writer import LeRobotWriter
from geco.recipe import config_for_dataset
from geco.sim.collect import CONTROL_FPS, collect
from geco.sim.evaluate import evaluate
from geco.sim.planner import PlannerSpec
from geco.sim.rollout import EvalSettings
from geco.training import TrainConfig, Trainer
from recipes.metaworld_profiles import FULL, QUICK, Profile

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "models" / "geco-metaworld-mt10"
SIDE_PYTHON = ROOT / ".venv-lerobot" / "bin" / "python"


def to_lerobot(dataset: EpisodeDataset, out: Path) -> Path:
    """Our dataset (state + prompt, as ``geco collect`` writes) as LeRobot v3.0."""
    state = dataset.columns["observation/state"].numpy()
    writer = LeRobotWriter(
        CONTROL_FPS,
        {"observation.state": state.shape[1], "action": dataset.meta.action_dim},
        robot_type="sawyer",
    )
    actions = dataset.actions.numpy()
    for start, end in dataset.episode_bounds():
        task = dataset.meta.prompts[int(dataset.columns["prompt"][start])]
        vectors = {"observation.state": state[start:end], "action": actions[start:end]}
        writer.add_episode(vectors, task)
    return writer.save(out)


def same_frames(a: EpisodeDataset, b: EpisodeDataset) -> bool:
    if a.spec != b.spec or a.episode_bounds() != b.episode_bounds():
        return False
    prompts_a = [a.meta.prompts[int(i)] for i in a.columns["prompt"]]
    prompts_b = [b.meta.prompts[int(i)] for i in b.columns["prompt"]]
    return bool(
        np.array_equal(a.actions, b.actions)
        and np.array_equal(a.columns["observation/state"], b.columns["observation/state"])
        and prompts_a == prompts_b
    )


def _config(p: Profile, dataset: EpisodeDataset) -> Any:
    return config_for_dataset(
        dataset,
        network=MLPConfig(**p.network),
        objective=ObjectiveConfig(alpha=0.8),
        encoder=EncoderConfig(embed_dim=p.embed_dim),
        name=f"{p.model_name}-lerobot",
    )


def _settings(p: Profile, steps: int) -> TrainConfig:
    return TrainConfig(
        steps=steps, batch_size=p.batch_size, lr=p.lr, warmup_steps=p.warmup_steps,
        ema_decay=p.ema_decay, seed=0, save_every=max(steps // 4, 1), progress=False,
    )  # fmt: skip


@dataclass(frozen=True)
class ReadFigures:
    """Reading the LeRobot copy back: its size, the time it took (and its parts), its bytes."""

    frames: int
    episodes: int
    wall_seconds: float
    parquet_seconds: float
    decode_seconds: float
    bytes_on_disk: int


@dataclass(frozen=True)
class TrainingComparison:
    """The same steps of the same recipe on the original and on the copy: what matched."""

    steps: int
    same_normalization: bool
    same_losses: bool
    same_weights: bool
    last_loss: float


@dataclass(frozen=True)
class TrainFigures:
    steps: int
    seconds: float


@dataclass(frozen=True)
class LerobotReport:
    """What ``lerobot.json`` holds (``to_json``); a stage that did not run (``None``) is left
    out: ``collect`` (demos already there), ``lerobot_reader`` (no side environment),
    ``same_training`` (``--compare-steps 0``), ``train`` and ``success`` (``--no-eval``)."""

    profile: str
    command: str
    collect: dict[str, Any] | None
    write_seconds: float
    read: ReadFigures
    same_frames_as_original: bool
    lerobot_reader: dict[str, Any] | None
    same_training: TrainingComparison | None
    train: TrainFigures | None
    success: dict[str, float] | None

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}

    def ok(self) -> bool:
        """The copy reads back frame for frame, LeRobot's reader agrees, training matches."""
        reader_ok = (self.lerobot_reader or {}).get("ok", True)
        same = self.same_training.same_weights if self.same_training is not None else True
        return bool(self.same_frames_as_original and reader_ok and same)


def compare_training(
    p: Profile, original: EpisodeDataset, copy: EpisodeDataset, steps: int, out: Path
) -> TrainingComparison:
    """``steps`` steps of the profile's recipe on each: the same normalisation, losses, weights?"""
    runs = []
    for name, dataset in (("original", original), ("lerobot", copy)):
        cfg = _config(p, dataset)
        trainer = Trainer(cfg, _settings(p, steps), dataset, out / name)
        losses = [trainer.train_step(step) for step in range(steps)]
        runs.append((cfg, losses, trainer.model.state_dict()))
    (cfg_a, loss_a, w_a), (cfg_b, loss_b, w_b) = runs
    return TrainingComparison(
        steps=steps,
        same_normalization=cfg_a.normalization == cfg_b.normalization,
        same_losses=loss_a == loss_b,
        same_weights=all(bool((w_a[k] == w_b[k]).all()) for k in w_a),
        last_loss=loss_b[-1],
    )


def train(p: Profile, dataset: EpisodeDataset, out: Path) -> TrainFigures:
    started = time.perf_counter()
    trainer = Trainer(_config(p, dataset), _settings(p, p.train_steps), dataset, out)
    trainer.run(resume=(out / "train_state" / "state.json").is_file())
    return TrainFigures(steps=trainer.step, seconds=round(time.perf_counter() - started, 1))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="the QUICK profile (smoke test)")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--data", type=Path, default=None, help="reuse collected demos")
    parser.add_argument("--no-eval", action="store_true", help="stop after reading (steps 1-4)")
    parser.add_argument(
        "--compare-steps", type=int, default=50,
        help="train this many steps on the original and on the copy and compare (0: skip)",
    )  # fmt: skip
    args = parser.parse_args()
    p = QUICK if args.quick else FULL
    out = args.out or ROOT / "runs" / f"metaworld-lerobot-{p.name}"
    out.mkdir(parents=True, exist_ok=True)
    data = args.data or out / "data" / "train"
    collected = None
    if not (data / "dataset.json").is_file():
        collected = collect(p.tasks, p.demos, data, seed=0, workers=p.workers)
    original = EpisodeDataset(data)
    t = time.perf_counter()
    copy = to_lerobot(original, out / "data" / "lerobot")
    write_seconds = round(time.perf_counter() - t, 3)
    t = time.perf_counter()
    dataset = EpisodeDataset(copy)
    read = ReadFigures(
        frames=len(dataset),
        episodes=dataset.meta.num_episodes,
        wall_seconds=round(time.perf_counter() - t, 3),
        parquet_seconds=dataset.meta.info["read_seconds"],
        decode_seconds=dataset.meta.info["decode_seconds"],
        bytes_on_disk=sum(f.stat().st_size for f in copy.rglob("*") if f.is_file()),
    )
    same = same_frames(original, dataset)
    reader = None
    if SIDE_PYTHON.is_file():
        check = subprocess.run(
            [str(SIDE_PYTHON), "-m", "benchmarks.metaworld.lerobot_check", str(copy)],
            capture_output=True, text=True, timeout=600, cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT / "client")},
        )  # fmt: skip
        lines = check.stdout.strip().splitlines()
        reader = json.loads(lines[-1]) if lines else {"error": check.stderr[-500:]}
    compared = None
    if args.compare_steps:
        compared = compare_training(p, original, dataset, args.compare_steps, out / "compare")
    trained, success = None, None
    if not args.no_eval:
        trained = train(p, dataset, out / "checkpoints" / "geco-lerobot")
        sampler = json.loads((BUNDLED / "config.json").read_text())["sampler"]
        settings = EvalSettings(  # the bundled model's K_max and τ for both
            tasks=p.tasks, episodes=p.episodes, max_steps=sampler["max_steps"],
            tolerance=sampler["tolerance"],
            episode_steps=p.episode_steps, batch=p.batch, workers=p.workers,
        )  # fmt: skip
        models = {"lerobot": out / "checkpoints" / "geco-lerobot"}
        if p is FULL:
            models["bundled"] = BUNDLED
        success = {}
        for name, folder in models.items():
            summary, results = evaluate(PlannerSpec(str(folder)), settings, desc=name)
            write_eval(out / "evals" / name, summary, results)
            success[name] = summary["mean"]["success"]
    report = LerobotReport(
        profile=p.name,
        command=" ".join(["python", "-m", "benchmarks.metaworld.from_lerobot", *sys.argv[1:]]),
        collect=collected,
        write_seconds=write_seconds,
        read=read,
        same_frames_as_original=same,
        lerobot_reader=reader,
        same_training=compared,
        train=trained,
        success=success,
    )
    (out / "lerobot.json").write_text(json.dumps(report.to_json(), indent=2) + "\n")
    print(json.dumps(report.to_json(), indent=2))
    return 0 if report.ok() else 1


if __name__ == "__main__":
    sys.exit(main())
