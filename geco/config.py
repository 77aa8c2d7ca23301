"""Typed, validated checkpoint configuration (the schema of a checkpoint's ``config.json``).

Every model field the network, objective, sampler, observation and action contracts need lives
here, so a checkpoint folder is self-describing. Unknown fields are refused (a typo must not be
silently ignored), and cross-field rules raise errors that quote the offending value. Derive
variants with ``replace(cfg, **changes)``: unlike pydantic's ``model_copy(update=...)``, it
validates the result.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Final, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

FORMAT_NAME: Final = "geco-checkpoint"
FORMAT_VERSION: Final = 1

#: The appendix schedule of the paper: η₁=0.1, η₂..₄=0.05, η₅..₁₆=0.02, η₁₇..₃₀=0.01.
PAPER_STEP_SIZES: tuple[float, ...] = (0.1,) + (0.05,) * 3 + (0.02,) * 12 + (0.01,) * 14

ModelT = TypeVar("ModelT", bound=BaseModel)


def replace(model: ModelT, /, **changes: Any) -> ModelT:
    """A copy of ``model`` with ``changes`` applied, validated as a new model would be.

    ``model.model_copy(update=...)`` skips validation: it can build a config that breaks the
    field constraints or the cross-field rules. Here the whole result is validated again, so a
    bad value raises ``pydantic.ValidationError`` naming its field (``sampler.tolerance``).

    A change to a field that holds a model may be a model instance (it replaces the value) or a
    mapping, which updates the current value field by field, recursively:
    ``replace(cfg, ood={"moving_average": {"window": 3}})`` keeps every other OOD setting. Any
    other value, a ``dict`` field's included, replaces the old one. A name that is not a field
    raises ``TypeError``. The original is left as it was.
    """
    return type(model).model_validate(_updated(model, changes))


def _updated(model: BaseModel, changes: Mapping[str, Any]) -> dict[str, Any]:
    """The data of ``model`` (nested models as plain data, so all of it is validated again)
    with ``changes`` applied, mappings merged into the models they change."""
    fields = type(model).model_fields
    unknown = sorted(str(name) for name in changes if name not in fields)
    if unknown:
        raise TypeError(f"{type(model).__name__} has no field(s) {unknown}")
    data = model.model_dump(round_trip=True)
    for name, change in changes.items():
        current = getattr(model, name)
        if isinstance(change, Mapping) and isinstance(current, BaseModel):
            data[name] = _updated(current, change)
        else:
            data[name] = change
    return data


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --- networks ---------------------------------------------------------------------------------


class _NetworkBase(_Strict):
    time_conditioning: bool = Field(
        False,
        description="Whether the network takes a time input t in [0, 1]. GeCO fields have "
        "none; the rectified-flow baseline and the plug-and-play path (t fixed at 0) do.",
    )
    dropout: float = Field(0.0, ge=0.0, lt=1.0)


class MLPConfig(_NetworkBase):
    """Flattened action chunk + condition tokens through residual MLP blocks (CPU default)."""

    kind: Literal["mlp"] = "mlp"
    hidden_dim: int = Field(512, gt=0)
    depth: int = Field(3, gt=0, description="Number of residual blocks.")


class UNet1dConfig(_NetworkBase):
    """Temporal convolution over the chunk with FiLM conditioning (diffusion-policy style)."""

    kind: Literal["unet1d"] = "unet1d"
    channels: tuple[int, ...] = Field((64, 128), min_length=1)
    kernel_size: int = Field(3, gt=0)

    @field_validator("kernel_size")
    @classmethod
    def _odd_kernel(cls, value: int) -> int:
        if value % 2 == 0:
            raise ValueError(f"kernel_size must be odd to keep the chunk length, got {value}")
        return value


class DiT1dConfig(_NetworkBase):
    """1-D transformer over the chunk with cross-attention to condition tokens (appendix A.2)."""

    kind: Literal["dit1d"] = "dit1d"
    d_model: int = Field(128, gt=0)
    n_heads: int = Field(4, gt=0)
    depth: int = Field(2, gt=0)

    @model_validator(mode="after")
    def _heads_divide(self) -> DiT1dConfig:
        if self.d_model % self.n_heads:
            raise ValueError(
                f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})"
            )
        return self


NetworkConfig = Annotated[MLPConfig | UNet1dConfig | DiT1dConfig, Field(discriminator="kind")]


# --- observation and action contracts ---------------------------------------------------------


class ObservationFeature(_Strict):
    """One observation key the policy consumes.

    ``state``: float vector ``[dim]``; ``image``: uint8 ``[H, W, 3]`` (openpi's HWC layout);
    ``prompt``: a string (its shape is ``[]``).
    """

    key: str = Field(min_length=1)
    kind: Literal["state", "image", "prompt"]
    dtype: Literal["float32", "uint8", "string"]
    shape: tuple[int, ...]

    @model_validator(mode="after")
    def _kind_matches(self) -> ObservationFeature:
        expected = {"state": "float32", "image": "uint8", "prompt": "string"}[self.kind]
        if self.dtype != expected:
            raise ValueError(f"feature {self.key!r}: kind {self.kind!r} needs dtype {expected!r}")
        if self.kind == "state" and (len(self.shape) != 1 or self.shape[0] <= 0):
            raise ValueError(f"feature {self.key!r}: a state needs shape [dim], got {self.shape}")
        if self.kind == "image" and (
            len(self.shape) != 3 or self.shape[2] != 3 or min(self.shape) <= 0
        ):
            raise ValueError(
                f"feature {self.key!r}: an image needs shape [H, W, 3], got {self.shape}"
            )
        if self.kind == "prompt" and self.shape != ():
            raise ValueError(f"feature {self.key!r}: a prompt has shape [], got {self.shape}")
        return self


class ObservationSpec(_Strict):
    features: tuple[ObservationFeature, ...] = Field(min_length=1)
    prompts: tuple[str, ...] = Field(
        (), description="Known instructions; index i+1 of the prompt embedding (0 is null)."
    )

    @model_validator(mode="after")
    def _unique_keys(self) -> ObservationSpec:
        keys = [f.key for f in self.features]
        duplicated = sorted({k for k in keys if keys.count(k) > 1})
        if duplicated:
            raise ValueError(f"observation keys must be unique, repeated: {duplicated}")
        if sum(f.kind == "prompt" for f in self.features) > 1:
            raise ValueError("at most one prompt feature is supported")
        return self

    def of_kind(self, kind: str) -> tuple[ObservationFeature, ...]:
        return tuple(f for f in self.features if f.kind == kind)


class ActionSpec(_Strict):
    key: str = "actions"
    horizon: int = Field(16, gt=0, description="T_a, actions per predicted chunk.")
    dim: int = Field(gt=0, description="d_a, the action dimension.")
    steps_per_call: int = Field(8, gt=0, description="Actions executed before replanning.")

    @model_validator(mode="after")
    def _steps_fit(self) -> ActionSpec:
        if self.steps_per_call > self.horizon:
            raise ValueError(
                f"steps_per_call ({self.steps_per_call}) cannot exceed horizon ({self.horizon})"
            )
        return self


class EncoderConfig(_Strict):
    embed_dim: int = Field(128, gt=0, description="E, the width of every condition token.")
    image_channels: tuple[int, ...] = Field((32, 64, 128), min_length=1)
    shared_image_encoder: bool = Field(True, description="One CNN for all views, or one each.")
    prompt_dropout: float = Field(
        0.1, ge=0.0, le=1.0, description="Training probability of replacing a prompt by null."
    )
    prompt_encoder: Literal["table", "hashed"] = Field(
        "table",
        description="'table': one learned embedding per known instruction (index i+1, 0 is "
        "null). 'hashed': hashed word uni-/bigrams and character 3-grams through an "
        "EmbeddingBag and an MLP, so every instruction, a new one included, has its own "
        "embedding; only an empty prompt (or dropout) gives the learned null vector.",
    )
    unknown_prompt: Literal["null", "separate"] = Field(
        "null",
        description="Table encoder only: where an unknown instruction goes. 'null': the null "
        "token (index 0), which training also sees through prompt dropout; 'separate': one "
        "extra row (index len(prompts) + 1) that training never uses.",
    )
    hash_buckets: int = Field(4096, gt=0, description="Hashed encoder: n-gram buckets.")
    prompt_max_ngrams: int = Field(
        256,
        gt=0,
        description="Hashed encoder: n-gram ids per prompt (words, then word bigrams, then "
        "character 3-grams, cut at this many); prompts are padded to it so a batch stacks.",
    )

    @model_validator(mode="after")
    def _unknown_prompt_needs_table(self) -> EncoderConfig:
        if self.unknown_prompt == "separate" and self.prompt_encoder != "table":
            raise ValueError(
                "unknown_prompt 'separate' needs prompt_encoder 'table' (the hashed encoder "
                f"embeds every instruction), got prompt_encoder {self.prompt_encoder!r}"
            )
        return self


# --- objective, sampler, normalisation, OOD ---------------------------------------------------


class ObjectiveConfig(_Strict):
    """Training objective.

    ``geco``: ``x_γ = γa + (1−γ)ε``, target ``(ε − a)·c(γ)``, with the truncated linear decay
    ``c = λ`` for ``γ ≤ α`` and ``λ(1−γ)/(1−α)`` above. ``α = 1`` means no truncation.
    ``rf``: rectified flow, ``x_t = (1−t)a + tε`` (t = 0 is data), target ``ε − a``.
    """

    kind: Literal["geco", "rf"] = "geco"
    scale: float = Field(4.0, gt=0, description="λ of c(γ).")
    alpha: float = Field(
        0.8,
        ge=0.0,
        le=1.0,
        description="Truncation onset α. The paper's appendix states 0.1 while its ablation "
        "finds 0.8 best; 0.8 is the default, 1.0 reproduces the no-truncation failure.",
    )
    fixed_time: float | None = Field(
        None,
        ge=0.0,
        le=1.0,
        description="For a GeCO field on a time-conditioned backbone (plug-and-play): the time "
        "value fed to the network, 0 being the clean-action end of rectified flow.",
    )
    warm_fraction: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="GeCO only: the share of each batch trained on warm-start iterates (what a "
        "replanning robot sends as prev_actions: the chunk's first n actions perturbed, the "
        "last of them repeated to the horizon) instead of x_γ, with the near-data target "
        "λ/(1−α)·(x − a). 0 trains on x_γ alone (the paper).",
    )
    warm_noise: tuple[float, float] = Field(
        (0.01, 0.5),
        description="(σ_min, σ_max): the warm iterate's perturbation, σ log-uniform in this "
        "range per chunk (normalised units).",
    )
    warm_held: tuple[int, int] | None = Field(
        None,
        description="(n_min, n_max): how many held actions a warm iterate has, uniform per "
        "chunk; None: from half of horizon − steps_per_call (rounded up) to all of it.",
    )

    @model_validator(mode="after")
    def _warm_valid(self) -> ObjectiveConfig:
        lo, hi = self.warm_noise
        if not 0.0 < lo <= hi:
            raise ValueError(f"warm_noise must satisfy 0 < σ_min ≤ σ_max, got {self.warm_noise}")
        if self.warm_held is not None and not 1 <= self.warm_held[0] <= self.warm_held[1]:
            raise ValueError(f"warm_held must satisfy 1 ≤ n_min ≤ n_max, got {self.warm_held}")
        if self.warm_fraction > 0 and (self.kind != "geco" or self.alpha >= 1.0):
            raise ValueError(
                "warm_fraction needs the geco objective with α < 1 (its near-data target is "
                f"λ/(1−α)·(x − a)), got kind {self.kind!r}, alpha {self.alpha}"
            )
        return self


class SamplerConfig(_Strict):
    step_sizes: tuple[float, ...] = Field(PAPER_STEP_SIZES, min_length=1)
    max_steps: int = Field(30, gt=0, description="K_max: the NFE budget per planning call.")
    tolerance: float = Field(0.4, ge=0.0, description="τ: stop when ‖f‖₂ < τ.")
    rf_steps: int = Field(10, gt=0, description="Euler steps of the rectified-flow sampler.")
    rf_proxy_time: float = Field(
        1.0, ge=0.0, le=1.0, description="t of the flow-matching-loss OOD proxy (paper: 1)."
    )
    warm_start: WarmStartConfig = Field(
        default_factory=lambda: WarmStartConfig(),
        description="How a call with `prev_actions` starts (older checkpoints: the defaults).",
    )

    @field_validator("step_sizes")
    @classmethod
    def _positive(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        bad = [v for v in value if not v > 0]
        if bad:
            raise ValueError(f"step sizes must be positive, got {bad}")
        return value


class StateStats(_Strict):
    mean: tuple[float, ...]
    std: tuple[float, ...]

    @model_validator(mode="after")
    def _same_length(self) -> StateStats:
        if len(self.mean) != len(self.std):
            raise ValueError(f"mean has {len(self.mean)} entries but std has {len(self.std)}")
        if any(s <= 0 for s in self.std):
            raise ValueError("std entries must be positive")
        return self


class NormalizationConfig(_Strict):
    """Dataset statistics: actions map [min, max] → [−1, 1]; states are standardised."""

    action_min: tuple[float, ...]
    action_max: tuple[float, ...]
    state: dict[str, StateStats] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _ordered(self) -> NormalizationConfig:
        if len(self.action_min) != len(self.action_max):
            raise ValueError("action_min and action_max differ in length")
        if any(lo > hi for lo, hi in zip(self.action_min, self.action_max, strict=True)):
            raise ValueError("action_min exceeds action_max somewhere")
        return self


class MovingAverageFilter(_Strict):
    window: int = Field(5, gt=0)
    threshold: float | None = Field(None, description="τ_ma; None until calibrated.")


class LeakyBucketFilter(_Strict):
    tau: float = Field(0.5, ge=0.0, description="Residual level that starts filling the bucket.")
    leak: float = Field(0.0, ge=0.0, le=1.0, description="λ, the leak per step.")
    capacity: float | None = Field(None, description="B; None until calibrated.")


class Standardisation(_Strict):
    mean: float
    std: float = Field(gt=0.0)


class ContrastScore(_Strict):
    """The served OOD score as a contrast of an early and a late residual of the descent
    (``geco.ood.contrast_score``): an in-distribution condition pulls *harder* early and
    settles *lower* late, so ``z(log r_late) − z(log r_early)`` separates better than either.
    Cold calls read both from their own trace; warm calls the early one from their cold probe
    row and the late one at the warm iterate (``WarmStartConfig.ood_score = "contrast"``)."""

    early_step: int = Field(2, ge=0, description="k of the early residual r_k.")
    early: Standardisation = Field(description="Of log r_early on in-distribution calls.")
    late: Standardisation = Field(description="Of log r_late on in-distribution calls.")


#: The planning call kinds an episode test is calibrated per (``geco_client.episode.CALL_KINDS``).
CallKind = Literal["first", "cold", "warm", "warm_prefix"]


class EpisodeTestConfig(_Strict):
    """The episode-level test (``geco_client.episode``): a CUSUM over an episode's calls on
    the served score, standardised per call kind and per known prompt."""

    kind: Literal["cusum"] = "cusum"
    threshold: float = Field(gt=0.0, description="h: the test fires when S exceeds it.")
    drift: float = Field(1.0, ge=0.0, description="k: the evidence per call allowed.")
    transform: Literal["log", "identity"] = "identity"
    kinds: dict[CallKind, Standardisation] = Field(
        description="Of g(score) per call kind (all prompts): 'first' (an episode's first "
        "call), 'cold' (a cold replan), 'warm', 'warm_prefix' (warm, holding a prefix). A kind "
        "left out is not calibrated: its calls add no evidence."
    )
    prompts: dict[str, dict[CallKind, Standardisation]] = Field(
        default_factory=dict,
        description="Per known prompt and call kind (a missing kind or an unknown prompt takes "
        "the all-prompt statistics).",
    )
    budget: float = Field(0.05, gt=0.0, lt=1.0, description="Per-episode false-alarm budget.")
    calibration: dict[str, float | int | str] = Field(default_factory=dict)

    @model_validator(mode="before")
    @classmethod
    def _before_call_kinds(cls, data: Any) -> Any:
        """A config written before call kinds: its ``cold`` statistics were fitted on
        episodes' first calls, its ``warm`` ones on warm calls."""
        if not isinstance(data, Mapping) or "kinds" in data or "cold" not in data:
            return data
        names = {"cold": "first", "warm": "warm"}
        out = {k: v for k, v in data.items() if k not in names}
        out["kinds"] = {new: data[old] for old, new in names.items() if old in data}
        out["prompts"] = {
            p: {names.get(k, k): v for k, v in by_kind.items()}
            for p, by_kind in (data.get("prompts") or {}).items()
        }
        return out


class OODConfig(_Strict):
    detector: Literal["score", "moving_average", "leaky_bucket"] = Field(
        "score", description="Which signal sets the served `ood` flag."
    )
    score_threshold: float | None = Field(
        None, description="τ_OOD on the score (‖f(â, s)‖₂, or the contrast if configured)."
    )
    moving_average: MovingAverageFilter = MovingAverageFilter()
    leaky_bucket: LeakyBucketFilter = LeakyBucketFilter()
    contrast: ContrastScore | None = Field(
        None, description="Serve the early/late contrast as the score (None: the final norm)."
    )
    episode: EpisodeTestConfig | None = Field(
        None, description="The calibrated episode-level test, served in metadata."
    )
    calibration: dict[str, float | int | str] = Field(
        default_factory=dict, description="Provenance of the thresholds (data, quantile, n)."
    )


class ProbeConfig(_Strict):
    """The cold probe row of a warm call (``WarmStartConfig.ood_score = "probe"``): a second row
    of the same call, started from the request's noise like a cold call, whose residuals give
    the OOD score. It runs beside the warm row, so its budget bounds the call's steps."""

    max_steps: int | None = Field(
        5,
        gt=0,
        description="The probe's budget; None: the call's own K_max and τ, i.e. exactly the "
        "cold call's score (and the checkpoint's `ood` thresholds apply).",
    )
    tolerance: float = Field(
        0.0, ge=0.0, description="The probe's τ when max_steps is set (0: all its steps)."
    )


class WarmStartConfig(_Strict):
    """A call with ``prev_actions`` (the robot's unexecuted actions, n of them) and
    ``inference_delay`` d: its first d actions are exactly ``prev_actions[:d]``; the descent
    starts from the previous actions instead of noise. Defaults chosen by measurement
    (``benchmarks/metaworld/WARM.md``)."""

    extension: Literal["repeat", "zero", "noise"] = Field(
        "repeat",
        description="The initial iterate past the n given actions: the last one repeated, the "
        "zero action (robot units), or the request's noise.",
    )
    offset: int = Field(0, ge=0, description="Schedule index of the warm descent's first step.")
    step_sizes: tuple[float, ...] | None = Field(
        None, min_length=1, description="The warm descent's own η schedule (None: the cold one)."
    )
    secant: tuple[float, float] | None = Field(
        (0.02, 0.25),
        description="(η_min, η_max): after its first step a warm row takes the secant "
        "(Barzilai–Borwein) step clipped to these bounds. None: the schedule.",
    )
    overlap: Literal["free", "soft", "hard"] = Field(
        "free",
        description="prev_actions after the held d: only the start (free), pulled towards "
        "with RTC's decaying weights times soft_weight (soft), or held as the prefix (hard).",
    )
    soft_weight: float = Field(10.0, ge=0.0, description="Gain of the soft pull (field units).")
    hold: Literal["frozen", "output"] = Field(
        "frozen",
        description="The d executing actions: frozen at prev_actions[:d] during the descent "
        "(constrained descent), or descended freely and replaced in the output only.",
    )
    max_steps: int | None = Field(
        None,
        gt=0,
        description="K_max of a warm call that sets no max_steps (None: sampler.max_steps, as "
        "a cold call). A warm call starts next to a solution, so it may need fewer.",
    )
    tolerance: float | None = Field(
        None, ge=0.0, description="τ of a warm call that sets none (None: sampler.tolerance)."
    )
    rf_start_time: float = Field(
        0.4,
        gt=0.0,
        le=1.0,
        description="Rectified flow (SDEdit-style): start at t₀ from (1−t₀)·prev + t₀·ε and "
        "integrate the remaining Euler steps.",
    )
    ood_score: Literal["first_residual", "probe", "final_residual", "contrast"] = Field(
        "first_residual",
        description="A warm call's OOD score: ‖f‖ at the warm iterate (its first evaluation, "
        "free part; no extra cost), the final residual of a cold probe row (`probe`), the "
        "warm row's own final residual (next to a zero of the field by construction: weak), "
        "or `contrast`: the probe row's early residual against the one at the warm iterate "
        "(`ood.contrast` of `ood` here).",
    )
    ood: OODConfig | None = Field(
        None,
        description="Thresholds for warm calls' OOD score, calibrated on warm calls. None: "
        "uncalibrated (never flags), except a probe that is the cold call (probe.max_steps "
        "None), which takes the checkpoint's `ood`.",
    )
    probe: ProbeConfig = Field(default_factory=lambda: ProbeConfig())

    @field_validator("step_sizes")
    @classmethod
    def _positive(cls, value: tuple[float, ...] | None) -> tuple[float, ...] | None:
        bad = [v for v in value or () if not v > 0]
        if bad:
            raise ValueError(f"step sizes must be positive, got {bad}")
        return value


class ReplanningConfig(_Strict):
    """How the model wants a robot to replan: the calls it was tuned and calibrated for.

    Served in the model's metadata (``replanning``); ``geco_client.ActionChunkBroker`` and
    ``geco-robot`` follow it unless told otherwise. Steps per call are ``action.steps_per_call``.
    """

    mode: Literal["cold", "warm"] = Field(
        "cold",
        description="cold: every call from noise; warm: each replan sends the unexecuted rest "
        "of the last chunk as prev_actions (a field fine-tuned on warm iterates wants this).",
    )


class GeCOConfig(_Strict):
    """The whole of a checkpoint's ``config.json``."""

    format: Literal["geco-checkpoint"] = FORMAT_NAME
    format_version: int = FORMAT_VERSION
    name: str = "geco-policy"
    version: str = "1"
    network: NetworkConfig
    encoder: EncoderConfig = EncoderConfig()
    objective: ObjectiveConfig = ObjectiveConfig()
    sampler: SamplerConfig = SamplerConfig()
    observation: ObservationSpec
    action: ActionSpec
    normalization: NormalizationConfig
    ood: OODConfig = OODConfig()
    replanning: ReplanningConfig = ReplanningConfig()
    provenance: dict[str, str | int | float] = Field(default_factory=dict)

    @field_validator("format_version")
    @classmethod
    def _known_version(cls, value: int) -> int:
        if value != FORMAT_VERSION:
            raise ValueError(
                f"format_version {value} is not supported by this release "
                f"(it reads version {FORMAT_VERSION})"
            )
        return value

    @model_validator(mode="after")
    def _consistent(self) -> GeCOConfig:
        n = self.normalization
        if len(n.action_min) != self.action.dim:
            raise ValueError(
                f"normalization has {len(n.action_min)} action entries, action.dim is "
                f"{self.action.dim}"
            )
        for feature in self.observation.of_kind("state"):
            stats = n.state.get(feature.key)
            if stats is None:
                raise ValueError(f"normalization.state lacks statistics for {feature.key!r}")
            if len(stats.mean) != feature.shape[0]:
                raise ValueError(
                    f"normalization.state[{feature.key!r}] has {len(stats.mean)} entries, the "
                    f"feature has shape {list(feature.shape)}"
                )
        needs_time = self.objective.kind == "rf" or self.objective.fixed_time is not None
        if needs_time != self.network.time_conditioning:
            raise ValueError(
                f"objective {self.objective.kind!r} with fixed_time={self.objective.fixed_time} "
                f"needs network.time_conditioning={needs_time}"
            )
        return self


SamplerConfig.model_rebuild()
