"""Load every checkpoint folder under the model repository, warm each up, pick the default."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geco.checkpoint import CONFIG_FILE
from geco.config import GeCOConfig
from geco.errors import CheckpointError
from geco.policy import GeCOPolicy, InferenceRequest

log = logging.getLogger(__name__)


class RepositoryError(Exception):
    """The repository cannot be served; the message names the folder and the problem."""


@dataclass
class Repository:
    policies: dict[str, GeCOPolicy]
    default: str
    failed: dict[str, str] = field(default_factory=dict)  # name → why, with --skip-bad-models


def load_repository(
    path: str | Path, device: str = "cpu", default: str | None = None, skip_bad: bool = False
) -> Repository:
    root = Path(path)
    if not root.is_dir():
        raise RepositoryError(f"{root}: model repository not found (no such directory)")
    folders = sorted(p for p in root.iterdir() if p.is_dir() and (p / CONFIG_FILE).exists())
    if not folders:
        raise RepositoryError(f"{root}: holds no checkpoint folder (a folder with {CONFIG_FILE})")
    policies: dict[str, GeCOPolicy] = {}
    failed: dict[str, str] = {}
    for folder in folders:
        try:
            policies[folder.name] = GeCOPolicy.from_checkpoint(folder, device)
        except CheckpointError as exc:
            if not skip_bad:
                raise RepositoryError(f"cannot serve model {folder.name!r}: {exc}") from exc
            log.error("skipping model %s: %s", folder.name, exc)
            failed[folder.name] = str(exc)
    if not policies:
        raise RepositoryError(f"{root}: no checkpoint loaded; failures: {failed}")
    chosen = default or next(iter(policies))
    if chosen not in policies:
        raise RepositoryError(f"default model {chosen!r} is not among {sorted(policies)}")
    return Repository(policies, chosen, failed)


def warm_up(policy: GeCOPolicy) -> None:
    """One full planning call on a neutral observation, so the first client pays no start-up."""
    policy.infer([InferenceRequest(neutral_observation(policy.cfg), seed=0)])


def neutral_observation(cfg: GeCOConfig) -> dict[str, object]:
    obs: dict[str, object] = {}
    for feature in cfg.observation.features:
        if feature.kind == "prompt":
            obs[feature.key] = cfg.observation.prompts[0] if cfg.observation.prompts else ""
        elif feature.kind == "state":
            stats = cfg.normalization.state[feature.key]
            obs[feature.key] = np.asarray(stats.mean, dtype=np.float32)
        else:
            obs[feature.key] = np.zeros(feature.shape, dtype=np.uint8)
    return obs


def model_metadata(name: str, policy: GeCOPolicy) -> dict[str, object]:
    """What the WebSocket metadata frame and ``GET /v1/models/{model}`` describe."""
    cfg = policy.cfg
    return {
        "model": name,
        "name": cfg.name,
        "version": cfg.version,
        "objective": cfg.objective.kind,
        "network": cfg.network.kind,
        "observation_spec": [
            {"key": f.key, "kind": f.kind, "dtype": f.dtype, "shape": list(f.shape)}
            for f in cfg.observation.features
        ],
        "prompts": list(cfg.observation.prompts),
        "action_spec": {
            "key": cfg.action.key,
            "horizon": cfg.action.horizon,
            "dim": cfg.action.dim,
            "dtype": "float32",
            "steps_per_call": cfg.action.steps_per_call,
        },
        "action_horizon": cfg.action.horizon,
        "sampler": {
            "max_steps": policy.default_max_steps,
            "tolerance": cfg.sampler.tolerance,
            "step_sizes": list(cfg.sampler.step_sizes),
        },
        "ood": {
            "detector": cfg.ood.detector,
            "score_threshold": cfg.ood.score_threshold,
            "calibrated": cfg.ood.score_threshold is not None,
        },
    }
