"""A LeRobot robot's side of the wire, in the main environment: the pickles a stock
``RobotClient`` sends (``benchmarks/serving/lerobot_peer.py``), its 2 MiB pieces, and its
reading of the reply."""

from __future__ import annotations

import pickle
from typing import Any

import grpc
import numpy as np

from benchmarks.serving.lerobot_peer import installed
from geco_client.proto.lerobot import services_pb2, services_pb2_grpc

HELPERS = "lerobot.async_inference.helpers"
PIECE_BYTES = 2 * 2**20  # lerobot.transport.utils.CHUNK_SIZE
STATE_NAMES = [f"s{i}.pos" for i in range(39)]
STATE = np.linspace(-0.5, 0.5, 39).astype(np.float32)


def features(
    names: list[str] = STATE_NAMES, cameras: dict[str, tuple[int, int, int]] | None = None
) -> dict[str, Any]:
    """``hw_to_dataset_features`` of a robot with these motors and cameras."""
    out: dict[str, Any] = {
        "observation.state": {"dtype": "float32", "shape": (len(names),), "names": list(names)}
    }
    for name, shape in (cameras or {}).items():
        out[f"observation.images.{name}"] = {
            "dtype": "image",
            "shape": shape,
            "names": ["height", "width", "channels"],
            "info": {"video.is_depth_map": False},
        }
    return out


def policy_setup(
    model: str = "geco-metaworld-mt10",
    feats: dict[str, Any] | None = None,
    actions_per_chunk: int = 8,
    helpers: str = HELPERS,
) -> bytes:
    with installed() as modules:
        cfg = modules[helpers].RemotePolicyConfig(
            "act", model, feats or features(), actions_per_chunk, "cpu"
        )
        return pickle.dumps(cfg)


def observation(
    timestep: int,
    must_go: bool = True,
    state: np.ndarray = STATE,
    task: str = "close the drawer",
    extra: dict[str, Any] | None = None,
    names: list[str] = STATE_NAMES,
) -> bytes:
    raw: dict[str, Any] = {n: float(v) for n, v in zip(names, state, strict=True)}
    raw.update(extra or {})
    raw["task"] = task
    with installed() as modules:
        obs = modules[HELPERS].TimedObservation(1000.0, timestep, raw, must_go=must_go)
        return pickle.dumps(obs)


def pieces(data: bytes, size: int = PIECE_BYTES) -> list[services_pb2.Observation]:
    """LeRobot's ``send_bytes_in_chunks``: END if this piece reaches the end, else BEGIN first,
    MIDDLE after."""
    state = services_pb2.TransferState
    out, sent = [], 0
    while sent < len(data):
        if sent + size >= len(data):
            kind = state.TRANSFER_END
        elif sent == 0:
            kind = state.TRANSFER_BEGIN
        else:
            kind = state.TRANSFER_MIDDLE
        out.append(services_pb2.Observation(transfer_state=kind, data=data[sent : sent + size]))
        sent += size
    return out


class Robot:
    """One robot: its own channel (its own TCP connection, so its own session)."""

    def __init__(self, target: str) -> None:
        self.channel = grpc.insecure_channel(
            target, options=[("grpc.use_local_subchannel_pool", 1)]
        )
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)

    def start(self, setup: bytes | None = None) -> None:
        self.stub.Ready(services_pb2.Empty(), timeout=10)
        self.stub.SendPolicyInstructions(
            services_pb2.PolicySetup(data=setup or policy_setup()), timeout=10
        )

    def send(self, data: bytes, size: int = PIECE_BYTES) -> None:
        self.stub.SendObservations(iter(pieces(data, size)), timeout=10)

    def actions(self, timeout: float = 10.0) -> list[Any]:
        reply = self.stub.GetActions(services_pb2.Empty(), timeout=timeout)
        return decode_actions(reply.data) if reply.data else []

    def close(self) -> None:
        self.channel.close()


def decode_actions(data: bytes) -> list[Any]:
    """The client's ``pickle.loads`` of ``Actions.data`` (its TimedAction, real torch)."""
    with installed():
        return pickle.loads(data)  # our own server's reply, as the client reads it
