"""Assemble a model config from a dataset and the user's choices (the ``geco train`` defaults)."""

from __future__ import annotations

from geco.config import (
    ActionSpec,
    DiT1dConfig,
    EncoderConfig,
    GeCOConfig,
    MLPConfig,
    NetworkConfig,
    ObjectiveConfig,
    SamplerConfig,
    UNet1dConfig,
)
from geco.data import EpisodeDataset
from geco.normalization import fit_normalization

NETWORK_DEFAULTS: dict[str, type[MLPConfig] | type[UNet1dConfig] | type[DiT1dConfig]] = {
    "mlp": MLPConfig,
    "unet1d": UNet1dConfig,
    "dit1d": DiT1dConfig,
}


def default_network(kind: str, time_conditioning: bool) -> NetworkConfig:
    if kind not in NETWORK_DEFAULTS:
        raise ValueError(f"unknown network {kind!r}; choose one of {sorted(NETWORK_DEFAULTS)}")
    return NETWORK_DEFAULTS[kind](time_conditioning=time_conditioning)


def config_for_dataset(
    dataset: EpisodeDataset,
    network: NetworkConfig | None = None,
    objective: ObjectiveConfig | None = None,
    encoder: EncoderConfig | None = None,
    sampler: SamplerConfig | None = None,
    horizon: int = 16,
    steps_per_call: int = 8,
    name: str = "geco-policy",
) -> GeCOConfig:
    """A config whose observation spec and normalisation come from ``dataset``."""
    objective = objective or ObjectiveConfig()
    time_conditioning = objective.kind == "rf" or objective.fixed_time is not None
    return GeCOConfig(
        name=name,
        network=network or MLPConfig(time_conditioning=time_conditioning),
        objective=objective,
        encoder=encoder or EncoderConfig(),
        sampler=sampler or SamplerConfig(),
        observation=dataset.spec,
        action=ActionSpec(
            horizon=horizon,
            dim=dataset.meta.action_dim,
            steps_per_call=min(steps_per_call, horizon),
        ),
        normalization=fit_normalization(dataset.actions.numpy(), dataset.state_arrays()),
    )
