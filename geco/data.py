"""Episode datasets on disk and the action-chunk windows training draws from them.

A dataset is a folder holding

- ``dataset.json``: ``{"format": "geco-dataset", "format_version": 1, "features": [...],
  "action_dim": D, "prompts": [...], "num_episodes": E, "num_steps": N, "info": {...}}`` with
  ``features`` the observation features (as in a checkpoint's observation spec);
- ``data.safetensors``: ``actions [N, D]`` float32, one tensor per state ``[N, S]`` float32 and
  image ``[N, H, W, 3]`` uint8 feature (named by its key), ``prompt_index [N]`` int64 into
  ``prompts`` when there is a prompt feature, and ``episode_ends [E]`` int64, the exclusive end
  step of each episode (episodes are stored back to back).

A LeRobot dataset folder (``meta/info.json``) loads too: see ``geco.lerobot``.

Training samples step i of an episode and the chunk ``actions[i : i + T_a]``; a chunk running
past the episode's end is padded by repeating the episode's last action (the robot holds still).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, ValidationError
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from geco.config import ObservationFeature, ObservationSpec
from geco.errors import DatasetError
from geco_client.lerobot.format import is_lerobot_dataset
from geco_client.lerobot.mapping import KeyMapping

META_FILE = "dataset.json"
DATA_FILE = "data.safetensors"


class DatasetMeta(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    format: Literal["geco-dataset"] = "geco-dataset"
    format_version: Literal[1] = 1
    features: tuple[ObservationFeature, ...]
    action_dim: int
    prompts: tuple[str, ...] = ()
    num_episodes: int
    num_steps: int
    info: dict[str, Any] = {}

    @property
    def spec(self) -> ObservationSpec:
        return ObservationSpec(features=self.features, prompts=self.prompts)


class DatasetWriter:
    """Collects episodes in memory, then writes the folder once."""

    def __init__(self, features: Sequence[ObservationFeature], action_dim: int) -> None:
        self.features = tuple(features)
        self.action_dim = action_dim
        self.prompts: list[str] = []
        self._columns: dict[str, list[np.ndarray]] = {f.key: [] for f in self.features}
        self._actions: list[np.ndarray] = []
        self._ends: list[int] = []

    def add_episode(
        self, observations: Mapping[str, np.ndarray | str], actions: np.ndarray
    ) -> None:
        """``observations[key]`` is ``[L, ...]`` per step, or one string for the prompt.

        Everything is checked before anything is kept, so a refused episode leaves no trace.
        """
        actions = np.asarray(actions, dtype=np.float32)
        length = actions.shape[0] if actions.ndim else 0
        if actions.shape != (length, self.action_dim) or length == 0:
            raise ValueError(f"actions must be [L>0, {self.action_dim}], got {actions.shape}")
        columns: dict[str, np.ndarray | str] = {}
        for feature in self.features:
            if feature.key not in observations:
                raise ValueError(f"{feature.key}: missing from the episode's observations")
            value = observations[feature.key]
            if feature.kind == "prompt":
                if not isinstance(value, str):
                    raise ValueError(f"{feature.key}: expected one string per episode")
                columns[feature.key] = value
                continue
            dtype = np.float32 if feature.kind == "state" else np.uint8
            column = np.asarray(value, dtype=dtype)
            if column.shape != (length, *feature.shape):
                raise ValueError(
                    f"{feature.key}: expected {[length, *feature.shape]}, got {column.shape}"
                )
            columns[feature.key] = column
        for key, entry in columns.items():
            if isinstance(entry, str):
                if entry not in self.prompts:
                    self.prompts.append(entry)
                entry = np.full(length, self.prompts.index(entry), dtype=np.int64)
            self._columns[key].append(entry)
        self._actions.append(actions)
        self._ends.append((self._ends[-1] if self._ends else 0) + length)

    def save(self, path: str | os.PathLike[str], info: Mapping[str, Any] | None = None) -> Path:
        if not self._ends:
            raise ValueError("no episodes to save")
        folder = Path(path)
        folder.mkdir(parents=True, exist_ok=True)
        tensors = {"actions": np.concatenate(self._actions), "episode_ends": np.array(self._ends)}
        for feature in self.features:
            name = "prompt_index" if feature.kind == "prompt" else feature.key
            tensors[name] = np.ascontiguousarray(np.concatenate(self._columns[feature.key]))
        save_file(tensors, str(folder / DATA_FILE))
        meta = DatasetMeta(
            features=self.features,
            action_dim=self.action_dim,
            prompts=tuple(self.prompts),
            num_episodes=len(self._ends),
            num_steps=self._ends[-1],
            info=dict(info or {}),
        )
        (folder / META_FILE).write_text(meta.model_dump_json(indent=2) + "\n")
        return folder


class EpisodeDataset:
    """The loaded dataset; ``chunks(index, horizon)`` cuts training windows.

    ``path`` is a geco dataset folder or a LeRobot one (``meta/info.json``: v3.0, v2.1), read
    through ``mapping`` (default :class:`geco_client.lerobot.KeyMapping`; see
    ``geco.lerobot.dataset``).
    """

    def __init__(self, path: str | os.PathLike[str], mapping: KeyMapping | None = None) -> None:
        folder = Path(path)
        if not (folder / META_FILE).exists() and is_lerobot_dataset(folder):
            from geco.lerobot.dataset import read_lerobot

            features, action_dim, prompts, arrays, info = read_lerobot(folder, mapping)
            ends = arrays["episode_ends"]
            self.meta = DatasetMeta(
                features=tuple(features),
                action_dim=action_dim,
                prompts=prompts,
                num_episodes=len(ends),
                num_steps=int(ends[-1]) if len(ends) else 0,
                info=info,
            )
            self._setup(folder, arrays, folder / "data")
            return
        if mapping is not None:
            raise DatasetError(folder, "is not a LeRobot dataset (no meta/info.json), so a "
                               "LeRobot key mapping does not apply")  # fmt: skip
        meta_file, data_file = folder / META_FILE, folder / DATA_FILE
        for file in (meta_file, data_file):
            if not file.is_file():
                raise DatasetError(
                    file, "missing; see geco.data for the dataset format (or give a LeRobot "
                    "dataset folder, with meta/info.json)"
                )  # fmt: skip
        try:
            self.meta = DatasetMeta.model_validate_json(meta_file.read_text())
        except ValidationError as exc:
            raise DatasetError(meta_file, f"invalid: {exc.errors()[0]['msg']}") from exc
        try:
            arrays = load_file(str(data_file))
        except (SafetensorError, OSError) as exc:
            raise DatasetError(data_file, f"unreadable ({exc})") from exc
        self._setup(folder, arrays, data_file)

    def _setup(self, folder: Path, arrays: Mapping[str, np.ndarray], data_file: Path) -> None:
        self.path = folder
        for name in ("actions", "episode_ends"):
            if name not in arrays:
                raise DatasetError(data_file, f"lacks the tensor {name!r}")
        self.actions = torch.from_numpy(arrays["actions"])  # [N, D]
        ends = torch.from_numpy(arrays["episode_ends"])  # [E]
        n = self.actions.shape[0]
        if ends.numel() == 0 or n == 0:
            raise DatasetError(data_file, "holds no episodes")
        if ends.numel() != self.meta.num_episodes or int(ends[-1]) != n:
            raise DatasetError(data_file, "episode_ends does not match actions / dataset.json")
        starts = torch.cat([torch.zeros(1, dtype=torch.long), ends[:-1]])
        lengths = ends - starts
        self.episode_end = torch.repeat_interleave(ends, lengths)  # [N] exclusive end per step
        self.columns: dict[str, torch.Tensor] = {}
        for feature in self.meta.features:
            name = "prompt_index" if feature.kind == "prompt" else feature.key
            if name not in arrays:
                raise DatasetError(data_file, f"lacks the tensor {name!r}")
            self.columns[feature.key] = torch.from_numpy(arrays[name])
            if self.columns[feature.key].shape[0] != n:
                raise DatasetError(data_file, f"{name!r} has a different step count")

    def __len__(self) -> int:
        return self.actions.shape[0]

    @property
    def spec(self) -> ObservationSpec:
        return self.meta.spec

    def chunks(self, index: torch.Tensor, horizon: int) -> torch.Tensor:
        """Action chunks ``[B, T_a, D]`` starting at steps ``index [B]``, end-padded."""
        offsets = index[:, None] + torch.arange(horizon)[None]  # [B, T_a]
        last = self.episode_end[index][:, None] - 1
        return self.actions[torch.minimum(offsets, last)]

    def observations(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        """Raw observation columns at ``index``: states float, images uint8, prompt indices
        (into ``prompts``, 0-based: the encoder's index is this + 1)."""
        return {key: column[index] for key, column in self.columns.items()}

    def state_arrays(self) -> dict[str, np.ndarray]:
        return {f.key: self.columns[f.key].numpy() for f in self.meta.features if f.kind == "state"}

    def episode_bounds(self) -> list[tuple[int, int]]:
        ends = sorted(set(self.episode_end.tolist()))
        return list(zip([0, *ends[:-1]], ends, strict=True))
