"""What the Open Inference Protocol says about the server and its models: server metadata,
model metadata (inputs and outputs with the batch dimension as -1, Triton's convention) and
Triton's model configuration (what ``perf_analyzer`` reads), for gRPC and REST alike.
"""

from __future__ import annotations

from typing import Any

from geco.policy import GeCOPolicy
from geco_server import __version__
from geco_server.oip.codec import FEATURE_DATATYPE, OUTPUTS, TRACE_OUTPUT, output_datatype
from geco_server.runtime.metadata import IMAGE_ENCODINGS, Replanning
from geco_server.runtime.service import InferenceService

SERVER_NAME = "geco-serve"
#: What this server supports of the protocol's extensions, as ``GET /v2`` reports them.
EXTENSIONS = ("binary_tensor_data", "parameters", "model_configuration")
PLATFORM = "geco_pytorch"


def input_metadata(policy: GeCOPolicy) -> list[dict[str, Any]]:
    return [
        {"name": f.key, "datatype": FEATURE_DATATYPE[f.kind], "shape": [-1, *f.shape]}
        for f in policy.cfg.observation.features
    ]


def output_metadata(policy: GeCOPolicy) -> list[dict[str, Any]]:
    action = policy.cfg.action
    shapes = {"actions": [-1, action.horizon, action.dim], TRACE_OUTPUT: [-1, -1]}
    return [
        {"name": name, "datatype": output_datatype(name), "shape": shapes.get(name, [-1])}
        for name in [*OUTPUTS, TRACE_OUTPUT]
    ]


def model_properties(policy: GeCOPolicy) -> dict[str, str]:
    cfg = policy.cfg
    replanning = Replanning.of(policy)
    return {
        "objective": cfg.objective.kind,
        "network": cfg.network.kind,
        "checkpoint_name": cfg.name,
        "steps_per_call": str(cfg.action.steps_per_call),
        "max_steps": str(policy.default_max_steps),
        "tolerance": str(cfg.sampler.tolerance),
        "ood_detector": cfg.ood.detector,
        "ood_score_threshold": ""
        if cfg.ood.score_threshold is None
        else str(cfg.ood.score_threshold),
        "ood_score": "contrast" if cfg.ood.contrast is not None else "norm",
        "ood_episode_test": "" if cfg.ood.episode is None else cfg.ood.episode.model_dump_json(),
        "prompts": "\n".join(cfg.observation.prompts),
        "image_encodings": ",".join(IMAGE_ENCODINGS if _has_images(policy) else ()),
        "residual_norms": "output only with the parameter return_trace",
        "prev_actions": "optional FP32 input [B, n, action_dim] (robot units): warm start from "
        "the robot's unexecuted actions; parameter inference_delay: how many execute meanwhile",
        # How the model wants to be called (runtime/metadata.Replanning).
        "replanning_mode": replanning.mode,
        "replanning_steps_per_call": str(replanning.steps_per_call),
        "replanning_calibrated_kinds": ",".join(replanning.calibrated_kinds),
    }


def _has_images(policy: GeCOPolicy) -> bool:
    return any(f.kind == "image" for f in policy.cfg.observation.features)


def model_metadata(name: str, policy: GeCOPolicy) -> dict[str, Any]:
    return {
        "name": name,
        "versions": [str(policy.cfg.version)],
        "platform": PLATFORM,
        "inputs": input_metadata(policy),
        "outputs": output_metadata(policy),
        "properties": model_properties(policy),
    }


def server_metadata() -> dict[str, Any]:
    return {"name": SERVER_NAME, "version": __version__, "extensions": list(EXTENSIONS)}


def model_config(name: str, policy: GeCOPolicy, service: InferenceService) -> dict[str, Any]:
    """Triton's model configuration (JSON field names), what perf_analyzer reads."""
    settings = service.settings
    inputs = []
    for f in policy.cfg.observation.features:
        entry: dict[str, Any] = {
            "name": f.key,
            "data_type": "TYPE_" + ("STRING" if f.kind == "prompt" else FEATURE_DATATYPE[f.kind]),
            "dims": list(f.shape) or [1],
        }
        if not f.shape:
            entry["reshape"] = {"shape": []}
        inputs.append(entry)
    outputs = []
    for out in output_metadata(policy):
        dims = out["shape"][1:]
        entry = {"name": out["name"], "data_type": "TYPE_" + out["datatype"], "dims": dims or [1]}
        if not dims:
            entry["reshape"] = {"shape": []}
        outputs.append(entry)
    return {
        "name": name,
        "platform": PLATFORM,
        "backend": "geco",
        "max_batch_size": settings.max_batch_size,
        "input": inputs,
        "output": outputs,
        "dynamic_batching": {"max_queue_delay_microseconds": settings.max_queue_delay_us},
    }
