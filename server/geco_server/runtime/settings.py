"""Server configuration: flags, each with a ``GECO_*`` environment variable as its default.

A flag ``--max-batch-size`` reads ``GECO_MAX_BATCH_SIZE`` when not given; flags win over the
environment, the environment over the built-in default.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any


@dataclass(frozen=True)
class ServerSettings:
    model_repository: str = "models"
    default_model: str | None = None
    host: str = "127.0.0.1"
    http_port: int = 8000
    grpc_port: int = 8001
    device: str = "cpu"
    max_batch_size: int = 32
    max_queue_delay_us: int = 500
    max_queue_size: int = 256
    batching: str = "iteration"
    max_request_bytes: int = 64 * 2**20
    max_steps_limit: int = 128
    # Connection caps: enough for a fleet of robots, small enough that a flood of idle sockets
    # cannot take the process's file descriptors (ulimit -n is often 1024).
    max_connections: int = 512
    max_grpc_calls: int = 512
    max_ws_message_bytes: int = 16 * 2**20
    client_timeout_s: float = 30.0
    api_key_file: str | None = None
    auth_health: bool = False
    auth_metrics: bool = False
    tls_cert_file: str | None = None
    tls_key_file: str | None = None
    skip_bad_models: bool = False
    # torch intra-op threads. 1 by measurement: a small field at batch 1 on this 2-core machine
    # answers in 5.5 ms with 1 thread and 20 ms with torch's default of 2 (OpenMP overhead on
    # tiny kernels). Raise it for image encoders or a paper-scale DiT; 0 keeps torch's default.
    threads: int = 1
    shutdown_grace_s: float = 30.0
    log_level: str = "info"
    log_format: str = "json"

    def __post_init__(self) -> None:
        for name in _POSITIVE:
            value = getattr(self, name)
            if not value > 0:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag} must be > 0, got {value}")

    @property
    def ws_max_size(self) -> int:
        """The WebSocket message cap in force: the smaller of the two byte limits."""
        return min(self.max_ws_message_bytes, self.max_request_bytes)


_HELP = {
    "model_repository": "folder of checkpoint folders, each served under its folder name",
    "default_model": "model served at ws://host:port/ (default: the only or first model)",
    "host": "address to bind (127.0.0.1 unless told otherwise; 0.0.0.0 for all)",
    "http_port": "HTTP + WebSocket port",
    "grpc_port": "gRPC port (geco.v1.PolicyService, Open Inference Protocol, health, reflection)",
    "device": "cpu or cuda",
    "max_batch_size": "most requests computed together",
    "max_queue_delay_us": "batch mode: wait this long for a batch to fill",
    "max_queue_size": "queued requests per model before 503 / RESOURCE_EXHAUSTED",
    "batching": "iteration (join mid-optimisation), batch, or none",
    "max_request_bytes": "largest request body / message accepted",
    "max_steps_limit": "largest per-request max_steps accepted",
    "max_connections": "HTTP + WebSocket connections open at once (more: 503)",
    "max_grpc_calls": "gRPC calls in flight at once, streams included (more: RESOURCE_EXHAUSTED)",
    "max_ws_message_bytes": "largest WebSocket message (larger: close 1009); at most "
    "--max-request-bytes",
    "client_timeout_s": "seconds a client gets to send an HTTP request's headers, and its body",
    "api_key_file": "file of accepted API keys, one per line; enables the key check",
    "auth_health": "with --api-key-file: health and readiness probes need the key too",
    "auth_metrics": "with --api-key-file: /metrics needs the key too",
    "tls_cert_file": "PEM certificate chain: serve HTTP and gRPC over TLS (with --tls-key-file)",
    "tls_key_file": "PEM private key of --tls-cert-file",
    "skip_bad_models": "serve the good checkpoints when some fail to load (and report them)",
    "threads": "torch intra-op threads (0: torch's default, the machine's cores)",
    "shutdown_grace_s": "seconds in-flight requests get to finish after SIGTERM",
    "log_level": "debug, info, warning or error",
    "log_format": "json or text",
}
#: Limits that must be positive (0 or less would refuse everything or disable the cap).
_POSITIVE = (
    "max_batch_size",
    "max_queue_size",
    "max_request_bytes",
    "max_steps_limit",
    "max_connections",
    "max_grpc_calls",
    "max_ws_message_bytes",
    "client_timeout_s",
)
_CHOICES = {
    "device": None,
    "batching": ["iteration", "batch", "none"],
    "log_level": ["debug", "info", "warning", "error"],
    "log_format": ["json", "text"],
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    for f in fields(ServerSettings):
        flag = "--" + f.name.replace("_", "-")
        env = "GECO_" + f.name.upper()
        help_text = f"{_HELP[f.name]} [env {env}; default {f.default}]"
        if f.type == "bool":
            parser.add_argument(flag, action="store_true", default=None, help=help_text)
            continue
        kind = {"int": int, "float": float}.get(str(f.type), str)
        parser.add_argument(
            flag, type=kind, default=None, choices=_CHOICES.get(f.name), help=help_text
        )


def settings_from(
    args: argparse.Namespace, environ: dict[str, str] | None = None
) -> ServerSettings:
    environ = dict(os.environ if environ is None else environ)
    values: dict[str, Any] = {}
    for f in fields(ServerSettings):
        given = getattr(args, f.name, None)
        if given is not None:
            values[f.name] = given
            continue
        env = environ.get("GECO_" + f.name.upper())
        if env is None:
            continue
        values[f.name] = _parse_env(f.name, str(f.type), env)
    return ServerSettings(**values)


def parse_settings(argv: Sequence[str] | None = None) -> ServerSettings:
    parser = argparse.ArgumentParser(prog="geco-serve")
    add_arguments(parser)
    return settings_from(parser.parse_args(argv))


def _parse_env(name: str, kind: str, raw: str) -> Any:
    env = "GECO_" + name.upper()
    try:
        if kind == "int":
            return int(raw)
        if kind == "float":
            return float(raw)
    except ValueError as exc:
        raise ValueError(f"{env}={raw!r} is not a valid {kind}") from exc
    if kind == "bool":
        if raw.lower() in ("1", "true", "yes", "on"):
            return True
        if raw.lower() in ("0", "false", "no", "off", ""):
            return False
        raise ValueError(f"{env}={raw!r} is not a boolean (use true or false)")
    choices = _CHOICES.get(name)
    if choices and raw not in choices:
        raise ValueError(f"{env}={raw!r} is not one of {choices}")
    return raw
