"""Server configuration: one validated model, each field a flag with a ``GECO_*`` variable.

A flag ``--max-batch-size`` reads ``GECO_MAX_BATCH_SIZE`` when not given; flags win over the
environment, the environment over the built-in default. Each field's help text sits next to
it; choices are ``Literal`` types; a bad value names the flag (or the variable) it came from.
"""

from __future__ import annotations

import argparse
import os
import re
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

_DEVICE = re.compile(r"cpu|cuda(:\d+)?")
#: How a model's scheduler batches requests (``runtime/scheduler.Scheduler``).
BatchingMode = Literal["iteration", "batch", "none"]


class ServerSettings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    model_repository: str = Field(
        "models", description="folder of checkpoint folders, each served under its folder name"
    )
    default_model: str | None = Field(
        None, description="model served at ws://host:port/ (default: the only or first model)"
    )
    host: str = Field(
        "127.0.0.1", description="address to bind (127.0.0.1 unless told otherwise; 0.0.0.0 all)"
    )
    http_port: int = Field(8000, ge=0, le=65535, description="HTTP + WebSocket port")
    grpc_port: int = Field(
        8001,
        ge=0,
        le=65535,
        description="gRPC port (geco.v1, Open Inference Protocol, health, reflection)",
    )
    device: str = Field("cpu", description="cpu, cuda or cuda:N")
    max_batch_size: int = Field(32, gt=0, description="most requests computed together")
    max_queue_delay_us: int = Field(
        500, ge=0, description="batch mode: wait this long for a batch to fill"
    )
    max_queue_size: int = Field(
        256, gt=0, description="queued requests per model before 503 / RESOURCE_EXHAUSTED"
    )
    batching: BatchingMode = Field(
        "iteration", description="iteration (join mid-optimisation), batch, or none"
    )
    # /score: its rows' own batch size, and how it gives way to live calls
    # (runtime/scheduler.BatchLimits; docs/architecture.md, "Live calls and batch work").
    # 512: /score at 0.86x (JSON lines) and 0.91x (parquet) of the in-process floor, against
    # 0.77x and 0.81x at 256, side by side (benchmarks/serving/score_floor.py); 128 was slower.
    score_batch_size: int = Field(
        512, gt=0, description="rows a /score step computes when no live call is recent"
    )
    score_live_rows: int = Field(
        16,
        gt=0,
        description="rows a /score step computes while live calls are recent (a live call "
        "waits for at most one such step)",
    )
    score_live_window_s: float = Field(
        1.0, ge=0, description="seconds after a live call during which /score steps stay small"
    )
    score_threads: int = Field(
        0, ge=0, description="torch intra-op threads of full-size /score steps (0: --threads)"
    )
    max_request_bytes: int = Field(
        64 * 2**20, gt=0, description="largest request body / message accepted"
    )
    max_steps_limit: int = Field(128, gt=0, description="largest per-request max_steps accepted")
    # Connection caps: enough for a fleet of robots, small enough that a flood of idle sockets
    # cannot take the process's file descriptors (ulimit -n is often 1024).
    max_connections: int = Field(
        512, gt=0, description="HTTP + WebSocket connections open at once (more: 503)"
    )
    max_grpc_calls: int = Field(
        512,
        gt=0,
        description="gRPC calls in flight at once, streams included (more: RESOURCE_EXHAUSTED)",
    )
    max_ws_message_bytes: int = Field(
        16 * 2**20,
        gt=0,
        description="largest WebSocket message (larger: close 1009); at most --max-request-bytes",
    )
    client_timeout_s: float = Field(
        30.0,
        gt=0,
        description="seconds a client gets to send an HTTP request's headers, and its body",
    )
    api_key_file: str | None = Field(
        None, description="file of accepted API keys, one per line; enables the key check"
    )
    auth_health: bool = Field(
        False, description="with --api-key-file: health and readiness probes need the key too"
    )
    auth_metrics: bool = Field(False, description="with --api-key-file: /metrics needs the key too")
    tls_cert_file: str | None = Field(
        None, description="PEM certificate chain: HTTP and gRPC over TLS (with --tls-key-file)"
    )
    tls_key_file: str | None = Field(None, description="PEM private key of --tls-cert-file")
    skip_bad_models: bool = Field(
        False, description="serve the good checkpoints when some fail to load (and report them)"
    )
    # torch intra-op threads. 1 by measurement: a small field at batch 1 on this 2-core machine
    # answers in 5.5 ms with 1 thread and 20 ms with torch's default of 2 (OpenMP overhead on
    # tiny kernels). Raise it for image encoders or a paper-scale DiT; 0 keeps torch's default.
    threads: int = Field(
        1, ge=0, description="torch intra-op threads (0: torch's default, the machine's cores)"
    )
    shutdown_grace_s: float = Field(
        30.0, ge=0, description="seconds in-flight requests get to finish after SIGTERM"
    )
    # 0: the drain begins at SIGTERM (a drain-aware balancer, or Kubernetes' preStop, took the
    # replica out first). Behind a balancer that only health-checks, set it above the time
    # that balancer takes to notice (deploy/ sets it; benchmarks/rolling measures it).
    lame_duck_s: float = Field(
        0.0,
        ge=0,
        description="after SIGTERM: seconds unready (/readyz 503, gRPC health NOT_SERVING) "
        "but still serving, before the drain",
    )
    # LeRobot's async inference (server/geco_server/lerobot): plaintext and keyless, as the
    # stock RobotClient speaks, so off unless a port is given and on loopback unless told.
    lerobot_port: int | None = Field(
        None,
        ge=0,
        le=65535,
        description="serve LeRobot's transport.AsyncInference (RobotClient) on this port",
    )
    lerobot_host: str = Field(
        "127.0.0.1", description="address of --lerobot-port (see SECURITY.md before changing)"
    )
    lerobot_models: str | None = Field(
        None,
        description="aliases a RobotClient's pretrained_name_or_path may name: NAME=MODEL,…",
    )
    lerobot_action_order: str | None = Field(
        None, description="the order of the action dimensions sent to LeRobot: 3,0,1,2"
    )
    lerobot_similarity_atol: float = Field(
        1.0,
        ge=0,
        description="LeRobot's similar-observation filter: state L2 distance (0: off)",
    )
    log_level: Literal["debug", "info", "warning", "error"] = Field(
        "info", description="debug, info, warning or error"
    )
    log_format: Literal["json", "text"] = Field("json", description="json or text")

    @field_validator("device")
    @classmethod
    def _known_device(cls, value: str) -> str:
        if not _DEVICE.fullmatch(value):
            raise ValueError("must be cpu, cuda or cuda:N")
        return value

    @property
    def ws_max_size(self) -> int:
        """The WebSocket message cap in force: the smaller of the two byte limits."""
        return min(self.max_ws_message_bytes, self.max_request_bytes)

    def replace(self, **changes: Any) -> ServerSettings:
        """A copy with ``changes``, validated again."""
        return validated({**self.model_dump(), **changes})


def validated(values: Mapping[str, Any]) -> ServerSettings:
    """``ServerSettings(**values)``, a failure re-worded as ``ValueError`` naming the flag."""
    try:
        return ServerSettings(**values)
    except ValidationError as exc:
        first = exc.errors()[0]
        name = str(first["loc"][0]) if first["loc"] else "settings"
        flag = "--" + name.replace("_", "-")
        message = first["msg"].removeprefix("Value error, ").replace("Input should be", "must be")
        if first["type"] == "greater_than":
            message = f"must be > {first['ctx']['gt']}"
        raise ValueError(f"{flag} {message}, got {first.get('input')!r}") from None


def _kind(name: str) -> tuple[type, tuple[str, ...] | None]:
    """The Python type of a field (``bool``, ``int``, ``float``, ``str``) and its choices."""
    annotation = typing.get_type_hints(ServerSettings)[name]
    if typing.get_origin(annotation) is Literal:
        return str, tuple(typing.get_args(annotation))
    args = [a for a in typing.get_args(annotation) if a is not type(None)] or [annotation]
    return args[0], None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    for name, field in ServerSettings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        env = "GECO_" + name.upper()
        help_text = f"{field.description} [env {env}; default {field.default}]"
        kind, choices = _kind(name)
        if kind is bool:
            parser.add_argument(flag, action="store_true", default=None, help=help_text)
            continue
        parser.add_argument(flag, type=kind, default=None, choices=choices, help=help_text)


def settings_from(
    args: argparse.Namespace, environ: Mapping[str, str] | None = None
) -> ServerSettings:
    environ = dict(os.environ if environ is None else environ)
    values: dict[str, Any] = {}
    for name in ServerSettings.model_fields:
        given = getattr(args, name, None)
        if given is not None:
            values[name] = given
            continue
        env = environ.get("GECO_" + name.upper())
        if env is not None:
            values[name] = _parse_env(name, env)
    return validated(values)


def parse_settings(argv: Sequence[str] | None = None) -> ServerSettings:
    parser = argparse.ArgumentParser(prog="geco-serve")
    add_arguments(parser)
    return settings_from(parser.parse_args(argv))


def _parse_env(name: str, raw: str) -> Any:
    env = "GECO_" + name.upper()
    kind, choices = _kind(name)
    if kind in (int, float):
        try:
            return kind(raw)
        except ValueError as exc:
            raise ValueError(f"{env}={raw!r} is not a valid {kind.__name__}") from exc
    if kind is bool:
        if raw.lower() in ("1", "true", "yes", "on"):
            return True
        if raw.lower() in ("0", "false", "no", "off", ""):
            return False
        raise ValueError(f"{env}={raw!r} is not a boolean (use true or false)")
    if choices and raw not in choices:
        raise ValueError(f"{env}={raw!r} is not one of {list(choices)}")
    return raw
