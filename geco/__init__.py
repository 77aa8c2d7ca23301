"""GeCO: generative control as optimisation over a stationary velocity field.

A time-unconditional field ``f(x, s)`` over action chunks, trained so demonstrations are its
zeros; inference descends it from noise and stops per sample once ``‖f‖ < τ`` (adaptive
compute), and the final ‖f‖ is an out-of-distribution score.
"""

from geco.checkpoint import load_model, save_checkpoint
from geco.config import GeCOConfig
from geco.data import DatasetWriter, EpisodeDataset
from geco.errors import CheckpointError, DatasetError, GeCOError, ObservationError
from geco.model import GeCOModel
from geco.policy import GeCOPolicy, InferenceRequest, PolicyOutput
from geco.sampler import GeCOOptimization, RowResult, geco_optimize, rf_euler_sample
from geco.training import TrainConfig, Trainer

__version__ = "0.1.0"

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
    "InferenceRequest",
    "ObservationError",
    "PolicyOutput",
    "RowResult",
    "TrainConfig",
    "Trainer",
    "__version__",
    "geco_optimize",
    "load_model",
    "rf_euler_sample",
    "save_checkpoint",
]
