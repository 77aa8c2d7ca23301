"""Training: AdamW, warm-up + cosine schedule, EMA weights, gradient clipping, progress bar,
periodic checkpoints, exact resume, and DDP under ``torchrun`` (gloo on CPU, NCCL on GPU).

Every step is a pure function of ``(seed, step, rank)``: the batch indices, noise, γ and prompt
dropout come from a generator seeded by them, and the learning rate is recomputed from the step.
So the state to resume is only the weights, the EMA and the optimiser moments — all tensors,
stored as safetensors (no pickle) in ``<output>/train_state/``.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from pathlib import Path

import torch
import torch.distributed as dist
from pydantic import BaseModel, ConfigDict, Field
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from tqdm import tqdm

from geco.checkpoint import model_card, save_checkpoint
from geco.config import GeCOConfig, replace
from geco.data import EpisodeDataset
from geco.errors import CheckpointError
from geco.model import GeCOModel
from geco.normalization import Normalizer

STATE_DIR = "train_state"


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    steps: int = Field(2000, gt=0)
    batch_size: int = Field(256, gt=0, description="Global batch, split across DDP ranks.")
    lr: float = Field(3e-4, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    warmup_steps: int = Field(100, ge=0)
    ema_decay: float = Field(0.999, ge=0, lt=1)
    grad_clip: float = Field(1.0, gt=0)
    seed: int = 0
    save_every: int = Field(500, gt=0)
    device: str = "cpu"
    progress: bool = True


def learning_rate(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to ``lr``, then cosine decay to 0 at ``steps``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def step_generator(seed: int, step: int, stream: int) -> torch.Generator:
    # Distinct, reproducible streams per (seed, step, stream); stream 0 draws the batch indices.
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 1_009 + stream)


class Trainer:
    def __init__(
        self,
        cfg: GeCOConfig,
        train: TrainConfig,
        dataset: EpisodeDataset,
        output: str | os.PathLike[str],
        init_weights: dict[str, Tensor] | None = None,
    ) -> None:
        self.cfg, self.train, self.dataset = cfg, train, dataset
        self.output = Path(output)
        self.rank, self.world = _init_distributed(train.device)
        if train.batch_size % self.world:
            raise ValueError(
                f"batch_size {train.batch_size} is not divisible by {self.world} ranks"
            )
        device = train.device
        if self.world > 1 and device == "cuda":
            device = f"cuda:{os.environ.get('LOCAL_RANK', '0')}"  # one GPU per rank
        self.device = torch.device(device)
        torch.manual_seed(train.seed)  # the initial weights
        self.model = GeCOModel(cfg).to(self.device)
        if init_weights is not None:
            self.model.load_state_dict(init_weights)
        self.module: nn.Module = self.model
        if self.world > 1:
            self.module = nn.parallel.DistributedDataParallel(self.model)
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=train.lr, weight_decay=train.weight_decay
        )
        self.ema = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        self.normalizer = Normalizer(cfg.normalization)
        self.step = 0

    # --- one step ---------------------------------------------------------------------------

    def batch(self, step: int) -> tuple[dict[str, Tensor], Tensor]:
        index = torch.randint(
            len(self.dataset),
            (self.train.batch_size,),
            generator=step_generator(self.train.seed, step, 0),
        )[self.rank :: self.world]
        raw = self.dataset.observations(index)
        batch: dict[str, Tensor] = {}
        for feature in self.cfg.observation.features:
            value = raw[feature.key]
            if feature.kind == "state":
                value = self.normalizer.normalize_state(feature.key, value)
            elif feature.kind == "prompt":
                value = value + 1  # dataset prompts are 0-based; 0 is the encoder's null token
            batch[feature.key] = value.to(self.device)
        actions = self.dataset.chunks(index, self.cfg.action.horizon)
        return batch, self.normalizer.normalize_actions(actions).to(self.device)

    def train_step(self, step: int) -> float:
        self.model.train()
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(step, self.train)
        batch, actions = self.batch(step)
        generator = step_generator(self.train.seed, step, 1 + self.rank)
        torch.manual_seed(generator.initial_seed())  # dropout draws from the global RNG
        loss = self.module(batch, actions, generator)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), self.train.grad_clip)
        self.optimizer.step()
        self._update_ema(step)
        return float(loss.detach())

    @torch.no_grad()
    def _update_ema(self, step: int) -> None:
        decay = min(self.train.ema_decay, (1 + step) / (10 + step))
        for key, value in self.model.state_dict().items():
            if value.is_floating_point():
                self.ema[key].lerp_(value.detach(), 1.0 - decay)
            else:
                self.ema[key].copy_(value)

    # --- the loop ---------------------------------------------------------------------------

    def run(self, resume: bool = False, stop_at: int | None = None) -> Path:
        """Train to ``steps`` (or stop early at ``stop_at``, saving: a time-boxed job)."""
        if resume:
            self.load_state()
        last = self.train.steps if stop_at is None else min(stop_at, self.train.steps)
        bar = tqdm(
            total=self.train.steps,
            initial=self.step,
            desc="train",
            unit="step",
            disable=not self.train.progress or self.rank != 0,
            mininterval=1.0,
        )
        started, loss = time.perf_counter(), float("nan")
        while self.step < last:
            loss = self.train_step(self.step)
            self.step += 1
            bar.update(1)
            lr = learning_rate(self.step - 1, self.train)
            bar.set_postfix(loss=f"{loss:.4f}", lr=f"{lr:.1e}", refresh=False)
            if self.step % self.train.save_every == 0 or self.step == last:
                self.save(loss, time.perf_counter() - started)
        bar.close()
        if self.world > 1:
            dist.barrier()
        return self.output

    # --- persistence ------------------------------------------------------------------------

    def save(self, loss: float, seconds: float) -> None:
        if self.rank != 0:
            return
        provenance = {
            **self.cfg.provenance,
            "data": str(self.dataset.path),
            "steps": self.step,
            "seed": self.train.seed,
            "final_loss": round(loss, 6),
            "code_revision": _code_revision(),
            "world_size": self.world,
        }
        cfg = replace(self.cfg, provenance=provenance)
        save_checkpoint(self.output, cfg, self.ema, model_card(cfg))
        state_dir = self.output / STATE_DIR
        state_dir.mkdir(parents=True, exist_ok=True)
        tensors = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        tensors |= {f"ema.{k}": v for k, v in self.ema.items()}
        optim = self.optimizer.state_dict()
        for pid, slots in optim["state"].items():
            tensors |= {f"optim.{pid}.{name}": t for name, t in slots.items()}
        tmp = state_dir / "state.safetensors.tmp"
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp))
        os.replace(tmp, state_dir / "state.safetensors")
        meta = {
            "step": self.step,
            "train": self.train.model_dump(),
            "config": json.loads(self.cfg.model_dump_json()),
            "param_groups": optim["param_groups"],
            "seconds": seconds,
        }
        (state_dir / "state.json").write_text(json.dumps(meta, indent=2) + "\n")

    def load_state(self) -> None:
        state_dir = self.output / STATE_DIR
        meta_file, tensor_file = state_dir / "state.json", state_dir / "state.safetensors"
        if not meta_file.is_file() or not tensor_file.is_file():
            raise CheckpointError(state_dir, "no training state to resume from")
        meta = json.loads(meta_file.read_text())
        saved = GeCOConfig.model_validate(meta["config"])
        if replace(saved, provenance={}) != replace(self.cfg, provenance={}):
            raise CheckpointError(meta_file, "was written for a different model config")
        tensors = load_file(str(tensor_file), device=str(self.device))
        self.model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        self.ema = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
        state: dict[int, dict[str, Tensor]] = {}
        for key, value in tensors.items():
            if key.startswith("optim."):
                _, pid, name = key.split(".", 2)
                state.setdefault(int(pid), {})[name] = value
        self.optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
        self.step = int(meta["step"])


def _init_distributed(device: str) -> tuple[int, int]:
    """(rank, world size): set up the process group when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return dist.get_rank(), dist.get_world_size()


def _code_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"
