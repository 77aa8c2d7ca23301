"""Load every checkpoint folder under the model repository and pick the default model.

Loading only: the warm-up before serving is ``warmup.py``'s, done by the service at start.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from geco.checkpoint import CONFIG_FILE
from geco.errors import CheckpointError
from geco.policy import GeCOPolicy
from geco_server.runtime.metadata import ModelMetadata

log = logging.getLogger(__name__)


class RepositoryError(Exception):
    """The repository cannot be served; the message names the folder and the problem."""


@dataclass
class Repository:
    policies: dict[str, GeCOPolicy]
    default: str
    failed: dict[str, str] = field(default_factory=dict)  # name → why, with --skip-bad-models
    metadata: dict[str, ModelMetadata] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, policy in self.policies.items():
            self.metadata.setdefault(name, ModelMetadata.of(name, policy))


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
