"""Checkpoint folders: ``config.json`` + ``model.safetensors`` (EMA weights) + ``README.md``.

Never pickle: weights are safetensors, configuration is JSON validated against
``GeCOConfig``. Loading refuses with a ``CheckpointError`` naming the file and the problem:
a missing folder or file, malformed JSON, unknown or invalid config fields or versions,
truncated or corrupted weights, missing, unexpected or mis-shaped tensors, non-finite weights.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import torch
from pydantic import ValidationError
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from geco.config import GeCOConfig
from geco.errors import CheckpointError
from geco.model import GeCOModel

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
CARD_FILE = "README.md"


def save_checkpoint(
    path: str | os.PathLike[str],
    cfg: GeCOConfig,
    state_dict: dict[str, torch.Tensor],
    card: str | None = None,
) -> Path:
    """Write a checkpoint folder atomically (a reader never sees half a checkpoint)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        (staging / CONFIG_FILE).write_text(cfg.model_dump_json(indent=2) + "\n")
        tensors = {k: v.detach().to("cpu").contiguous() for k, v in state_dict.items()}
        save_file(tensors, str(staging / WEIGHTS_FILE), metadata={"format": "pt"})
        (staging / CARD_FILE).write_text(card if card is not None else model_card(cfg))
        # Keep anything else already in the folder (e.g. train_state/) and swap our files in.
        target.mkdir(exist_ok=True)
        for name in (CONFIG_FILE, WEIGHTS_FILE, CARD_FILE):
            (staging / name).chmod(0o644)  # readable by a server running as another user
            os.replace(staging / name, target / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def load_config(path: str | os.PathLike[str]) -> GeCOConfig:
    folder = _folder(path)
    file = folder / CONFIG_FILE
    if not file.is_file():
        raise CheckpointError(file, "missing; a checkpoint folder needs config.json")
    try:
        raw = json.loads(file.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(file, f"not valid JSON ({exc})") from exc
    if not isinstance(raw, dict):
        raise CheckpointError(file, "must hold a JSON object")
    try:
        return GeCOConfig.model_validate(raw)
    except ValidationError as exc:
        raise CheckpointError(file, f"invalid config: {_describe_validation(exc)}") from exc


def load_state_dict(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    file = _folder(path) / WEIGHTS_FILE
    if not file.is_file():
        raise CheckpointError(file, "missing; a checkpoint folder needs model.safetensors")
    try:
        return load_file(str(file), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(file, f"truncated or corrupted safetensors file ({exc})") from exc


def load_model(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[GeCOConfig, GeCOModel]:
    """The validated config and the model with its EMA weights, in eval mode."""
    cfg = load_config(path)
    state = load_state_dict(path)
    model = GeCOModel(cfg)
    _check_tensors(_folder(path) / WEIGHTS_FILE, model.state_dict(), state)
    model.load_state_dict(state)
    return cfg, model.to(device).eval()


def model_card(cfg: GeCOConfig, results: dict[str, object] | None = None) -> str:
    """A README.md for the checkpoint: what it is, what it expects, how it was made."""
    lines = [
        f"# {cfg.name} (version {cfg.version})",
        "",
        f"A {'GeCO' if cfg.objective.kind == 'geco' else 'rectified-flow'} policy with a "
        f"`{cfg.network.kind}` field network.",
        "",
        "## Inputs",
        "",
        *[
            f"- `{f.key}`: {f.kind}, {f.dtype}, shape {list(f.shape)}"
            for f in cfg.observation.features
        ],
        "",
        "## Outputs",
        "",
        f"- `{cfg.action.key}`: float32 [{cfg.action.horizon}, {cfg.action.dim}] in robot units; "
        f"execute {cfg.action.steps_per_call} before replanning",
        "",
        "## Sampler defaults",
        "",
        f"- K_max {cfg.sampler.max_steps}, τ {cfg.sampler.tolerance}, "
        f"{len(cfg.sampler.step_sizes)} step sizes",
        f"- OOD detector `{cfg.ood.detector}`, score threshold {cfg.ood.score_threshold}",
        "",
        "## Provenance",
        "",
        *[f"- {k}: {v}" for k, v in sorted(cfg.provenance.items())],
    ]
    if results:
        lines += ["", "## Evaluation", "", *[f"- {k}: {v}" for k, v in results.items()]]
    return "\n".join(lines) + "\n"


def _folder(path: str | os.PathLike[str]) -> Path:
    folder = Path(path)
    if not folder.is_dir():
        raise CheckpointError(folder, "not a checkpoint folder (no such directory)")
    return folder


def _check_tensors(
    file: Path, expected: dict[str, torch.Tensor], found: dict[str, torch.Tensor]
) -> None:
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            file,
            f"tensors do not match the config's network: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}",
        )
    for key, tensor in expected.items():
        if tuple(found[key].shape) != tuple(tensor.shape):
            raise CheckpointError(
                file,
                f"tensor {key!r} has shape {list(found[key].shape)}, the config's network "
                f"needs {list(tensor.shape)}",
            )
        if found[key].dtype != tensor.dtype:
            raise CheckpointError(
                file, f"tensor {key!r} has dtype {found[key].dtype}, expected {tensor.dtype}"
            )
        if found[key].is_floating_point() and not torch.isfinite(found[key]).all():
            raise CheckpointError(file, f"tensor {key!r} contains NaN or Inf")


def _describe_validation(exc: ValidationError) -> str:
    parts = []
    for error in exc.errors()[:5]:
        where = ".".join(str(p) for p in error["loc"]) or "(top level)"
        parts.append(f"{where}: {error['msg']}")
    return "; ".join(parts)
