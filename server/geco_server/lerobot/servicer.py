"""``transport.AsyncInference``: LeRobot's four calls on the one ``InferenceService``.

- ``Ready``: a fresh session for the calling robot (``sessions.py``); others are untouched.
- ``SendPolicyInstructions``: the ``RemotePolicyConfig`` decoded (allow-list), its
  ``pretrained_name_or_path`` resolved to a served model (an operator alias or a repository
  folder name; nothing is ever downloaded), the robot's features mapped onto the model's spec
  and ``actions_per_chunk`` checked against the horizon. Any ``policy_type`` is accepted: the
  model, not the type, decides what runs. NOT_FOUND / INVALID_ARGUMENT say what is wrong.
- ``SendObservations``: the pieces reassembled (BEGIN resets, MIDDLE appends, END ends; a
  lone END is a whole small payload) up to a cap of what the robot's declared features need,
  decoded, checked against the session's mapping, then offered to LeRobot's filter.
- ``GetActions``: waits up to ``POLL_S`` (LeRobot's 2 s) for the session's observation, plans
  it through ``InferenceService.infer`` (batched with every other transport's calls) and
  answers ``list[TimedAction]``; empty ``data`` when nothing arrived. Errors are gRPC
  statuses, never an empty answer.

Every call but an empty poll is counted in ``geco_requests_total{transport="lerobot"}``; a
refused pickle also in ``geco_lerobot_refused_pickles_total{reason}``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from typing import Any, TypeVar

import grpc
from prometheus_client import Counter

from geco_client.proto.lerobot import services_pb2, services_pb2_grpc
from geco_server.grpc.common import unary_handler
from geco_server.lerobot.decode import read_observation, read_policy_setup
from geco_server.lerobot.features import feature_map
from geco_server.lerobot.replies import timed_actions
from geco_server.lerobot.sessions import Session, SessionTable, Setup
from geco_server.lerobot.unpickler import REASONS, RefusedPickle
from geco_server.runtime.accounting import RequestCount
from geco_server.runtime.dataplane import InferParameters, InferRequest
from geco_server.runtime.errors import InvalidRequest, ModelNotFound, ServerError
from geco_server.runtime.service import InferenceService

log = logging.getLogger(__name__)

TRANSPORT = "lerobot"
#: How long ``GetActions`` waits for an observation before answering empty (LeRobot's
#: ``obs_queue_timeout``), at most the call's own deadline.
POLL_S = 2.0
#: Bytes a reassembled observation may exceed its declared features by (keys, the task,
#: pickle framing), and the floor of the cap.
SLACK_BYTES = 1 << 20
PIECE = services_pb2.TransferState


Req = TypeVar("Req")
Resp = TypeVar("Resp")


class SessionMissing(ServerError):
    grpc_code, outcome, status = "FAILED_PRECONDITION", "invalid", 400

    def __init__(self) -> None:
        super().__init__("no policy set up for this robot: call Ready, then SendPolicyInstructions")


def _count_refusal(servicer: Any, exc: ServerError, context: grpc.aio.ServicerContext) -> None:
    if isinstance(exc, RefusedPickle):
        servicer.refused.labels(exc.reason).inc()
        log.warning("refused a LeRobot pickle from %s: %s", context.peer(), exc.message)


def handled(
    method: Callable[[Any, Req, grpc.aio.ServicerContext], Awaitable[Resp]],
) -> Callable[[Any, Req, grpc.aio.ServicerContext], Awaitable[Resp]]:
    """A ``ServerError`` becomes its status (a refused pickle counted), anything else INTERNAL
    "internal error": never UNKNOWN, never a traceback."""
    return unary_handler(method, on_error=_count_refusal)


def observation_cap(setup: Setup, limit: int) -> int:
    """The most bytes a robot with these features can need for one observation."""
    declared = 0
    for feature in setup.policy.features.values():
        itemsize = 1 if feature.dtype in ("image", "video", "uint8") else 8
        declared += math.prod(feature.shape) * itemsize
    return min(limit, 2 * declared + SLACK_BYTES)


class AsyncInferenceServicer(services_pb2_grpc.AsyncInferenceServicer):
    def __init__(
        self,
        service: InferenceService,
        sessions: SessionTable,
        aliases: Mapping[str, str],
        action_order: tuple[int, ...] | None,
        max_bytes: int,
    ) -> None:
        self.service = service
        self.sessions = sessions
        self.aliases = dict(aliases)
        self.action_order = action_order
        self.max_bytes = max_bytes
        self.refused = Counter(
            "geco_lerobot_refused_pickles_total",
            "LeRobot payloads the allow-list unpickler refused, by reason.",
            ("reason",),
            registry=service.metrics.registry,
        )
        for reason in REASONS:
            self.refused.labels(reason)

    # --- helpers ------------------------------------------------------------------------------

    def _count(self) -> RequestCount:
        return self.service.count(TRANSPORT)

    def _session(self, context: grpc.aio.ServicerContext, count: RequestCount) -> Session:
        session = self.sessions.get(context.peer())
        if session is None or session.setup is None:
            raise SessionMissing()
        count.model = session.setup.model
        return session

    def _resolve(self, name: str) -> str:
        model = self.aliases.get(name, name)
        if model not in self.service.schedulers:
            known = sorted({*self.aliases, *self.service.schedulers})
            raise ModelNotFound(
                f"pretrained_name_or_path {name!r} is not served here (models are never "
                f"downloaded); choose one of {known}"
            )
        return model

    # --- the four calls -----------------------------------------------------------------------

    @handled
    async def Ready(
        self, request: services_pb2.Empty, context: grpc.aio.ServicerContext
    ) -> services_pb2.Empty:
        with self._count():
            self.sessions.ready(context.peer())
            log.info("LeRobot robot %s ready (a fresh session)", context.peer())
            return services_pb2.Empty()

    @handled
    async def SendPolicyInstructions(
        self, request: services_pb2.PolicySetup, context: grpc.aio.ServicerContext
    ) -> services_pb2.Empty:
        with self._count() as count:
            policy = read_policy_setup(request.data)
            model = self._resolve(policy.model)
            count.model = model
            meta = self.service.metadata(model)
            if policy.actions_per_chunk > meta.action.horizon:
                raise InvalidRequest(
                    f"actions_per_chunk {policy.actions_per_chunk} exceeds model {model!r}'s "
                    f"horizon of {meta.action.horizon} actions",
                    key="actions_per_chunk",
                )
            features = feature_map(policy, model, meta.observation, self.action_order)
            session = self.sessions.get(context.peer()) or self.sessions.ready(context.peer())
            session.setup = Setup(
                policy, model, features, policy.actions_per_chunk, meta.action.horizon
            )
            log.info(
                "LeRobot robot %s: %s (%s, policy_type %s) -> model %s, %d actions per chunk",
                context.peer(),
                policy.model,
                policy.helpers,
                policy.policy_type,
                model,
                policy.actions_per_chunk,
            )
            return services_pb2.Empty()

    @handled
    async def SendObservations(
        self,
        request_iterator: AsyncIterator[services_pb2.Observation],
        context: grpc.aio.ServicerContext,
    ) -> services_pb2.Empty:
        with self._count() as count:
            session = self._session(context, count)
            assert session.setup is not None
            setup = session.setup
            data = await self._reassemble(request_iterator, observation_cap(setup, self.max_bytes))
            obs = read_observation(data)
            state = setup.features.state(obs)
            observation = setup.features.observation(obs, state)
            if self.sessions.get(context.peer()) is session:  # not reset meanwhile
                session.offer(obs, state, observation)
            return services_pb2.Empty()

    async def _reassemble(self, pieces: AsyncIterator[services_pb2.Observation], cap: int) -> bytes:
        buffer = bytearray()
        async for piece in pieces:
            state = piece.transfer_state
            if state == PIECE.TRANSFER_BEGIN:
                buffer.clear()
            elif state not in (PIECE.TRANSFER_MIDDLE, PIECE.TRANSFER_END):
                raise InvalidRequest(f"unknown transfer_state {state}", key="transfer_state")
            if len(buffer) + len(piece.data) > cap:
                raise RefusedPickle(
                    "too_large", f"the observation exceeds {cap} bytes, what its features need"
                )
            buffer += piece.data
            if state == PIECE.TRANSFER_END:
                return bytes(buffer)
        raise InvalidRequest("the observation stream ended before its TRANSFER_END piece")

    @handled
    async def GetActions(
        self, request: services_pb2.Empty, context: grpc.aio.ServicerContext
    ) -> services_pb2.Actions:
        session = self.sessions.get(context.peer())
        if session is None or session.setup is None:
            with self._count():
                raise SessionMissing()
        remaining = context.time_remaining()
        wait = POLL_S if remaining is None else max(0.0, min(POLL_S, remaining - 0.05))
        plan = await session.take(wait)
        if plan is None:
            return services_pb2.Actions()
        setup = session.setup
        with self._count() as count:
            count.model = setup.model
            parameters = InferParameters(prev_actions=plan.prev_actions)
            result = await self.service.infer(
                InferRequest(plan.observation, parameters),
                model=setup.model,
                timeout_s=context.time_remaining(),
                connection=context.peer(),
            )
            rows, labels, stamps = session.planned(plan, result.actions)
            data = timed_actions(setup.policy.helpers, setup.features.actions(rows), labels, stamps)
            return services_pb2.Actions(data=data)
