"""The LeRobot port: ``transport.AsyncInference`` on its own gRPC server, opt-in.

Started only when ``--lerobot-port`` is given, bound to ``--lerobot-host`` (127.0.0.1 unless
told otherwise), in the same process and event loop as the other transports. Plaintext and
without keys, because that is all the stock ``RobotClient`` speaks: SECURITY.md says how to
reach it from a robot safely. Messages up to LeRobot's own limit (4 MiB) each way; a
reassembled observation up to what its robot's features need, at most ``--max-request-bytes``.
"""

from __future__ import annotations

import logging

import grpc

from geco_client.proto.lerobot import services_pb2_grpc
from geco_server.grpc.server import GrpcStartError, address
from geco_server.lerobot.features import parse_action_order
from geco_server.lerobot.servicer import AsyncInferenceServicer
from geco_server.lerobot.sessions import SessionTable
from geco_server.runtime.service import InferenceService
from geco_server.runtime.settings import ServerSettings

log = logging.getLogger(__name__)

#: LeRobot's gRPC message limit, both ways (``lerobot.transport.utils.MAX_MESSAGE_SIZE``).
MESSAGE_BYTES = 4 * 2**20


def parse_aliases(text: str | None) -> dict[str, str]:
    """``--lerobot-models`` ("user/act_so100=geco-metaworld-mt10,b=c"): name -> served model."""
    aliases: dict[str, str] = {}
    for item in (text or "").split(","):
        if not item.strip():
            continue
        name, sep, model = item.partition("=")
        if not sep or not name.strip() or not model.strip():
            raise ValueError(f"--lerobot-models entries are NAME=MODEL, got {item!r}")
        aliases[name.strip()] = model.strip()
    return aliases


class LeRobotServer:
    def __init__(self, service: InferenceService, settings: ServerSettings) -> None:
        self.settings = settings
        aliases = parse_aliases(settings.lerobot_models)
        unknown = sorted(m for m in aliases.values() if m not in service.repository.policies)
        if unknown:
            raise ValueError(
                f"--lerobot-models names models not in the repository: {unknown}; "
                f"serving {sorted(service.repository.policies)}"
            )
        dims = {p.cfg.action.dim for p in service.repository.policies.values()}
        order = None
        if settings.lerobot_action_order:
            if len(dims) != 1:
                raise ValueError("--lerobot-action-order needs every model's action width equal")
            order = parse_action_order(settings.lerobot_action_order, dims.pop())
        self.sessions = SessionTable(settings.lerobot_similarity_atol)
        self.servicer = AsyncInferenceServicer(
            service, self.sessions, aliases, order, settings.max_request_bytes
        )
        self.server = grpc.aio.server(
            options=[
                ("grpc.max_receive_message_length", MESSAGE_BYTES + 2**16),
                ("grpc.max_send_message_length", MESSAGE_BYTES),
                ("grpc.so_reuseport", 0),
            ],
            maximum_concurrent_rpcs=settings.max_grpc_calls,
        )
        services_pb2_grpc.add_AsyncInferenceServicer_to_server(self.servicer, self.server)
        self.port: int | None = None

    async def start(self) -> int:
        port = self.settings.lerobot_port
        assert port is not None
        target = address(self.settings.lerobot_host, port)
        try:
            bound = self.server.add_insecure_port(target)
        except RuntimeError as exc:
            raise GrpcStartError(f"cannot serve LeRobot on {target}: {exc}") from exc
        if not bound:
            raise GrpcStartError(f"cannot serve LeRobot on {target}")
        self.port = bound
        await self.server.start()
        log.info("LeRobot async inference on %s:%d (plaintext)", self.settings.lerobot_host, bound)
        return bound

    async def stop(self, grace_s: float) -> None:
        await self.server.stop(grace_s)
        log.info("LeRobot server stopped")


async def start_lerobot(
    service: InferenceService, settings: ServerSettings
) -> LeRobotServer | None:
    """The started LeRobot server, or None when ``--lerobot-port`` is not given."""
    if settings.lerobot_port is None:
        return None
    server = LeRobotServer(service, settings)
    await server.start()
    return server
