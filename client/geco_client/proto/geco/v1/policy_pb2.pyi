from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class InferParameters(_message.Message):
    __slots__ = ("max_steps", "tolerance", "seed", "return_trace", "timeout_s", "prev_actions", "inference_delay")
    MAX_STEPS_FIELD_NUMBER: _ClassVar[int]
    TOLERANCE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    RETURN_TRACE_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    PREV_ACTIONS_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_DELAY_FIELD_NUMBER: _ClassVar[int]
    max_steps: int
    tolerance: float
    seed: int
    return_trace: bool
    timeout_s: float
    prev_actions: Tensor
    inference_delay: int
    def __init__(self, max_steps: _Optional[int] = ..., tolerance: _Optional[float] = ..., seed: _Optional[int] = ..., return_trace: _Optional[bool] = ..., timeout_s: _Optional[float] = ..., prev_actions: _Optional[_Union[Tensor, _Mapping]] = ..., inference_delay: _Optional[int] = ...) -> None: ...

class InferRequest(_message.Message):
    __slots__ = ("id", "model", "observation", "prompt", "parameters", "encoded_images")
    class ObservationEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    class EncodedImagesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: bytes
        def __init__(self, key: _Optional[str] = ..., value: _Optional[bytes] = ...) -> None: ...
    ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    PARAMETERS_FIELD_NUMBER: _ClassVar[int]
    ENCODED_IMAGES_FIELD_NUMBER: _ClassVar[int]
    id: str
    model: str
    observation: _containers.MessageMap[str, Tensor]
    prompt: str
    parameters: InferParameters
    encoded_images: _containers.ScalarMap[str, bytes]
    def __init__(self, id: _Optional[str] = ..., model: _Optional[str] = ..., observation: _Optional[_Mapping[str, Tensor]] = ..., prompt: _Optional[str] = ..., parameters: _Optional[_Union[InferParameters, _Mapping]] = ..., encoded_images: _Optional[_Mapping[str, bytes]] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_ms", "policy_infer_ms", "server_infer_ms", "prev_total_ms")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    POLICY_INFER_MS_FIELD_NUMBER: _ClassVar[int]
    SERVER_INFER_MS_FIELD_NUMBER: _ClassVar[int]
    PREV_TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    policy_infer_ms: float
    server_infer_ms: float
    prev_total_ms: float
    def __init__(self, queue_ms: _Optional[float] = ..., policy_infer_ms: _Optional[float] = ..., server_infer_ms: _Optional[float] = ..., prev_total_ms: _Optional[float] = ...) -> None: ...

class InferResponse(_message.Message):
    __slots__ = ("id", "actions", "nfe", "ood_score", "ood", "converged", "model", "version", "residual_norms", "seed", "timing", "warm_started")
    ID_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    NFE_FIELD_NUMBER: _ClassVar[int]
    OOD_SCORE_FIELD_NUMBER: _ClassVar[int]
    OOD_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_NORMS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    WARM_STARTED_FIELD_NUMBER: _ClassVar[int]
    id: str
    actions: Tensor
    nfe: int
    ood_score: float
    ood: bool
    converged: bool
    model: str
    version: str
    residual_norms: _containers.RepeatedScalarFieldContainer[float]
    seed: int
    timing: Timing
    warm_started: bool
    def __init__(self, id: _Optional[str] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ..., nfe: _Optional[int] = ..., ood_score: _Optional[float] = ..., ood: _Optional[bool] = ..., converged: _Optional[bool] = ..., model: _Optional[str] = ..., version: _Optional[str] = ..., residual_norms: _Optional[_Iterable[float]] = ..., seed: _Optional[int] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., warm_started: _Optional[bool] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message", "key")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    KEY_FIELD_NUMBER: _ClassVar[int]
    code: str
    message: str
    key: str
    def __init__(self, code: _Optional[str] = ..., message: _Optional[str] = ..., key: _Optional[str] = ...) -> None: ...

class StreamInferResponse(_message.Message):
    __slots__ = ("id", "response", "error")
    ID_FIELD_NUMBER: _ClassVar[int]
    RESPONSE_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    id: str
    response: InferResponse
    error: Error
    def __init__(self, id: _Optional[str] = ..., response: _Optional[_Union[InferResponse, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class GetMetadataRequest(_message.Message):
    __slots__ = ("model",)
    MODEL_FIELD_NUMBER: _ClassVar[int]
    model: str
    def __init__(self, model: _Optional[str] = ...) -> None: ...

class ObservationFeature(_message.Message):
    __slots__ = ("key", "kind", "dtype", "shape")
    KEY_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    key: str
    kind: str
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, key: _Optional[str] = ..., kind: _Optional[str] = ..., dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ...) -> None: ...

class ActionSpec(_message.Message):
    __slots__ = ("key", "horizon", "dim", "dtype", "steps_per_call")
    KEY_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    STEPS_PER_CALL_FIELD_NUMBER: _ClassVar[int]
    key: str
    horizon: int
    dim: int
    dtype: str
    steps_per_call: int
    def __init__(self, key: _Optional[str] = ..., horizon: _Optional[int] = ..., dim: _Optional[int] = ..., dtype: _Optional[str] = ..., steps_per_call: _Optional[int] = ...) -> None: ...

class SamplerDefaults(_message.Message):
    __slots__ = ("max_steps", "tolerance", "step_sizes")
    MAX_STEPS_FIELD_NUMBER: _ClassVar[int]
    TOLERANCE_FIELD_NUMBER: _ClassVar[int]
    STEP_SIZES_FIELD_NUMBER: _ClassVar[int]
    max_steps: int
    tolerance: float
    step_sizes: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, max_steps: _Optional[int] = ..., tolerance: _Optional[float] = ..., step_sizes: _Optional[_Iterable[float]] = ...) -> None: ...

class OodSetup(_message.Message):
    __slots__ = ("detector", "score_threshold", "calibrated", "score", "call_false_alarm_rate", "episode_test")
    DETECTOR_FIELD_NUMBER: _ClassVar[int]
    SCORE_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    CALIBRATED_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    CALL_FALSE_ALARM_RATE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_TEST_FIELD_NUMBER: _ClassVar[int]
    detector: str
    score_threshold: float
    calibrated: bool
    score: str
    call_false_alarm_rate: float
    episode_test: bool
    def __init__(self, detector: _Optional[str] = ..., score_threshold: _Optional[float] = ..., calibrated: _Optional[bool] = ..., score: _Optional[str] = ..., call_false_alarm_rate: _Optional[float] = ..., episode_test: _Optional[bool] = ...) -> None: ...

class Replanning(_message.Message):
    __slots__ = ("mode", "steps_per_call", "calibrated_kinds")
    MODE_FIELD_NUMBER: _ClassVar[int]
    STEPS_PER_CALL_FIELD_NUMBER: _ClassVar[int]
    CALIBRATED_KINDS_FIELD_NUMBER: _ClassVar[int]
    mode: str
    steps_per_call: int
    calibrated_kinds: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, mode: _Optional[str] = ..., steps_per_call: _Optional[int] = ..., calibrated_kinds: _Optional[_Iterable[str]] = ...) -> None: ...

class ModelMetadata(_message.Message):
    __slots__ = ("model", "name", "version", "objective", "network", "observation", "prompts", "action", "sampler", "ood", "models", "default_model", "json", "image_encodings", "replanning")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OBJECTIVE_FIELD_NUMBER: _ClassVar[int]
    NETWORK_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    PROMPTS_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    OOD_FIELD_NUMBER: _ClassVar[int]
    MODELS_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_MODEL_FIELD_NUMBER: _ClassVar[int]
    JSON_FIELD_NUMBER: _ClassVar[int]
    IMAGE_ENCODINGS_FIELD_NUMBER: _ClassVar[int]
    REPLANNING_FIELD_NUMBER: _ClassVar[int]
    model: str
    name: str
    version: str
    objective: str
    network: str
    observation: _containers.RepeatedCompositeFieldContainer[ObservationFeature]
    prompts: _containers.RepeatedScalarFieldContainer[str]
    action: ActionSpec
    sampler: SamplerDefaults
    ood: OodSetup
    models: _containers.RepeatedScalarFieldContainer[str]
    default_model: str
    json: str
    image_encodings: _containers.RepeatedScalarFieldContainer[str]
    replanning: Replanning
    def __init__(self, model: _Optional[str] = ..., name: _Optional[str] = ..., version: _Optional[str] = ..., objective: _Optional[str] = ..., network: _Optional[str] = ..., observation: _Optional[_Iterable[_Union[ObservationFeature, _Mapping]]] = ..., prompts: _Optional[_Iterable[str]] = ..., action: _Optional[_Union[ActionSpec, _Mapping]] = ..., sampler: _Optional[_Union[SamplerDefaults, _Mapping]] = ..., ood: _Optional[_Union[OodSetup, _Mapping]] = ..., models: _Optional[_Iterable[str]] = ..., default_model: _Optional[str] = ..., json: _Optional[str] = ..., image_encodings: _Optional[_Iterable[str]] = ..., replanning: _Optional[_Union[Replanning, _Mapping]] = ...) -> None: ...
