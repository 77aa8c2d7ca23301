"""GeCO: generative control as optimisation over a stationary velocity field.

A time-unconditional field ``f(x, s)`` over action chunks, trained so demonstrations are its
zeros; inference descends it from noise and stops per sample once ``‖f‖ < τ`` (adaptive
compute), and the final ‖f‖ is an out-of-distribution score.

The public names below load on first use (PEP 562): ``import geco.policy`` in a server does
not pull in training (tqdm, the optimiser loop) through this package.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from geco.checkpoint import load_model, save_checkpoint
    from geco.config import GeCOConfig, replace
    from geco.data import DatasetWriter, EpisodeDataset
    from geco.errors import CheckpointError, DatasetError, GeCOError, ObservationError
    from geco.model import GeCOModel
    from geco.policy import GeCOPolicy, PolicyOutput, PolicyRequest
    from geco.sampler import GeCOOptimization, RowResult, geco_optimize, rf_euler_sample
    from geco.training import TrainConfig, Trainer

__version__ = "0.1.0"

#: Public name → the module that defines it.
_EXPORTS = {
    "CheckpointError": "geco.errors",
    "DatasetError": "geco.errors",
    "DatasetWriter": "geco.data",
    "EpisodeDataset": "geco.data",
    "GeCOConfig": "geco.config",
    "GeCOError": "geco.errors",
    "GeCOModel": "geco.model",
    "GeCOOptimization": "geco.sampler",
    "GeCOPolicy": "geco.policy",
    "PolicyRequest": "geco.policy",
    "ObservationError": "geco.errors",
    "PolicyOutput": "geco.policy",
    "RowResult": "geco.sampler",
    "TrainConfig": "geco.training",
    "Trainer": "geco.training",
    "geco_optimize": "geco.sampler",
    "load_model": "geco.checkpoint",
    "replace": "geco.config",
    "rf_euler_sample": "geco.sampler",
    "save_checkpoint": "geco.checkpoint",
}

__all__ = [
    "CheckpointError",
    "DatasetError",
    "DatasetWriter",
    "EpisodeDataset",
    "GeCOConfig",
    "GeCOError",
    "GeCOModel",
    "GeCOOptimization",
    "GeCOPolicy",
    "ObservationError",
    "PolicyOutput",
    "PolicyRequest",
    "RowResult",
    "TrainConfig",
    "Trainer",
    "__version__",
    "geco_optimize",
    "load_model",
    "replace",
    "rf_euler_sample",
    "save_checkpoint",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
