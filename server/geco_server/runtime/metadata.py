"""What a served model tells its clients, as one typed object each transport renders.

``ModelMetadata.of(name, policy)`` is built once per model at start; the WebSocket metadata
frame and ``GET /v1/models/{model}`` send :meth:`ModelMetadata.wire` (a map), ``geco.v1``
renders the same fields into its ``ModelMetadata`` message, and the Open Inference Protocol
reads the specs from it and serves the replanning advice as model properties.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from geco.config import OODConfig
from geco.policy import GeCOPolicy
from geco_client.episode import EpisodeTest

#: What an image feature's value may be: the raw uint8 array, or JPEG or PNG bytes
#: (``codec/images.py``).
IMAGE_ENCODINGS = ("raw", "jpeg", "png")


@dataclass(frozen=True)
class FeatureSpec:
    key: str
    kind: str  # "state", "image" or "prompt"
    dtype: str
    shape: tuple[int, ...]


@dataclass(frozen=True)
class ActionSpec:
    key: str
    horizon: int
    dim: int
    steps_per_call: int
    dtype: str = "float32"


@dataclass(frozen=True)
class SamplerDefaults:
    max_steps: int
    tolerance: float
    step_sizes: tuple[float, ...]


@dataclass(frozen=True)
class OodSetup:
    detector: str
    score_threshold: float | None
    score: str = "norm"  # "norm" (‖f‖) or "contrast" (geco.ood.contrast_score)
    #: The nominal per-call false-alarm rate of the ``ood`` flag (1 − calibration quantile).
    call_false_alarm_rate: float | None = None
    #: The calibrated episode-level test (``geco_client.episode``), or None.
    episode: dict[str, Any] | None = None

    @property
    def calibrated(self) -> bool:
        return self.score_threshold is not None

    @classmethod
    def of(cls, cfg: OODConfig) -> OodSetup:
        quantile = cfg.calibration.get("quantile")
        rate = None
        if cfg.score_threshold is not None and isinstance(quantile, int | float):
            rate = round(1.0 - float(quantile), 6)
        return cls(
            detector=cfg.detector,
            score_threshold=cfg.score_threshold,
            score="contrast" if cfg.contrast is not None else "norm",
            call_false_alarm_rate=rate,
            episode=cfg.episode.model_dump(mode="json") if cfg.episode is not None else None,
        )


@dataclass(frozen=True)
class Replanning:
    """How the model wants to be called (``ReplanningConfig``): cold or warm replans, the
    actions executed per call, and the call kinds its episode-level OOD test has statistics
    for (``geco_client.episode.CALL_KINDS``)."""

    mode: str
    steps_per_call: int
    calibrated_kinds: tuple[str, ...]

    @classmethod
    def of(cls, policy: GeCOPolicy) -> Replanning:
        cfg = policy.cfg
        kinds: tuple[str, ...] = ()
        if cfg.ood.episode is not None:
            spec = cfg.ood.episode.model_dump(mode="json")
            kinds = EpisodeTest.from_wire(spec).calibrated_kinds
        return cls(cfg.replanning.mode, cfg.action.steps_per_call, kinds)

    def wire(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "steps_per_call": self.steps_per_call,
            "calibrated_kinds": list(self.calibrated_kinds),
        }


@dataclass(frozen=True)
class ModelMetadata:
    model: str  # the name it is served under (its folder)
    name: str  # the checkpoint's own name
    version: str
    objective: str
    network: str
    observation: tuple[FeatureSpec, ...]
    prompts: tuple[str, ...]
    action: ActionSpec
    sampler: SamplerDefaults
    ood: OodSetup
    replanning: Replanning

    @classmethod
    def of(cls, name: str, policy: GeCOPolicy) -> ModelMetadata:
        cfg = policy.cfg
        return cls(
            model=name,
            name=cfg.name,
            version=str(cfg.version),
            objective=cfg.objective.kind,
            network=cfg.network.kind,
            observation=tuple(
                FeatureSpec(f.key, f.kind, f.dtype, tuple(f.shape))
                for f in cfg.observation.features
            ),
            prompts=tuple(cfg.observation.prompts),
            action=ActionSpec(
                cfg.action.key, cfg.action.horizon, cfg.action.dim, cfg.action.steps_per_call
            ),
            sampler=SamplerDefaults(
                policy.default_max_steps, cfg.sampler.tolerance, tuple(cfg.sampler.step_sizes)
            ),
            ood=OodSetup.of(cfg.ood),
            replanning=Replanning.of(policy),
        )

    @property
    def image_encodings(self) -> tuple[str, ...]:
        """What the model's image features accept (none for a model without cameras)."""
        return IMAGE_ENCODINGS if any(f.kind == "image" for f in self.observation) else ()

    @property
    def prompt_key(self) -> str | None:
        """The key of the prompt feature, or None for a model without one."""
        return next((f.key for f in self.observation if f.kind == "prompt"), None)

    def wire(self) -> dict[str, Any]:
        """The metadata as a map: the WebSocket's first frame and ``GET /v1/models/{m}``."""
        return {
            "model": self.model,
            "name": self.name,
            "version": self.version,
            "objective": self.objective,
            "network": self.network,
            "observation_spec": [
                {"key": f.key, "kind": f.kind, "dtype": f.dtype, "shape": list(f.shape)}
                for f in self.observation
            ],
            "prompts": list(self.prompts),
            "image_encodings": list(self.image_encodings),
            "action_spec": {
                "key": self.action.key,
                "horizon": self.action.horizon,
                "dim": self.action.dim,
                "dtype": self.action.dtype,
                "steps_per_call": self.action.steps_per_call,
            },
            "action_horizon": self.action.horizon,  # openpi clients read this key
            "sampler": {
                "max_steps": self.sampler.max_steps,
                "tolerance": self.sampler.tolerance,
                "step_sizes": list(self.sampler.step_sizes),
            },
            "ood": {
                "detector": self.ood.detector,
                "score_threshold": self.ood.score_threshold,
                "calibrated": self.ood.calibrated,
                "score": self.ood.score,
                "call_false_alarm_rate": self.ood.call_false_alarm_rate,
                "episode": self.ood.episode,
            },
            "replanning": self.replanning.wire(),
        }
