"""The timed rounds of ``lerobot_overhead``: one observation, three ways to plan it.

- ``geco_v1``: ``PolicyService.Infer`` of the observation (the request built once);
- ``protocol``: LeRobot's protocol driven directly over gRPC, as a stock ``RobotClient`` makes
  its calls: ``pickle.dumps`` of a ``TimedObservation`` (must_go, its timestep 1000 past the
  last so each is planned cold, like ``geco_v1``'s), ``SendObservations`` of LeRobot's pieces
  while a ``GetActions`` long-poll is already waiting, then ``pickle.loads`` of the reply's
  ``list[TimedAction]``. What the server adds over ``geco_v1`` is this minus ``geco_v1``;
- ``stock``: LeRobot's own ``RobotClient`` (side environment only): its ``send_observation``
  of the same ``TimedObservation``, timed until its action-receiver thread has merged the
  chunk into its queue (``_aggregate_action_queues`` returned).

In the main environment (``lerobot_overhead --in-process``) the first two run with LeRobot's
classes as ``lerobot_peer`` writes them. In a side environment this module runs as ``python -m
benchmarks.serving.lerobot_rounds`` (the repository root, ``client/`` and ``tests/lerobot/``
on ``PYTHONPATH``; the stock client writes its ``logs/`` in the cwd), times all three with
LeRobot's own classes and transport, and prints one JSON object: the latencies (ms) by path
and the server's own time per call of each.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import pickle
import re
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import grpc
import numpy as np

from benchmarks.serving.common import interleaved

PROMPT = "close the drawer"
CHUNK = 8  # actions_per_chunk
#: The Meta-World robot's 39 state names (``lerobot_robot_metaworld.STATE_NAMES``).
_OBJECTS = [f"obj{o}_{a}" for o in (1, 2) for a in ("x", "y", "z", "qw", "qx", "qy", "qz")]
STATE_NAMES = (
    "hand_x", "hand_y", "hand_z", "gripper", *_OBJECTS,
    *(f"prev_{n}" for n in ("hand_x", "hand_y", "hand_z", "gripper", *_OBJECTS)),
    "goal_x", "goal_y", "goal_z",
)  # fmt: skip
Round = Callable[[int], object]
PIECE_BYTES = 2 * 2**20  # lerobot.transport.utils.CHUNK_SIZE
_SUM = re.compile(r"^geco_request_duration_seconds_sum\{(?P<labels>[^}]*)\} (?P<value>\S+)$", re.M)


def server_seconds(http_port: int, model: str) -> dict[str, float]:
    """``geco_request_duration_seconds_sum`` of ``model`` by transport, so far (the server's
    own time in its handlers; ``GetActions``' wait for an observation is not in it)."""
    url = f"http://127.0.0.1:{http_port}/metrics"
    with urllib.request.urlopen(url, timeout=10) as reply:
        text = reply.read().decode()
    out: dict[str, float] = {}
    for match in _SUM.finditer(text):
        labels = dict(re.findall(r'(\w+)="([^"]*)"', match["labels"]))
        if labels.get("model") == model and "transport" in labels:
            out[labels["transport"]] = out.get(labels["transport"], 0.0) + float(match["value"])
    return out


def lerobot_pieces(pb: ModuleType, data: bytes, size: int = PIECE_BYTES) -> Iterator[Any]:
    """LeRobot's ``send_bytes_in_chunks``: END if this piece reaches the end, else BEGIN first,
    MIDDLE after (a payload of ``size`` or less is one END piece)."""
    state, sent = pb.TransferState, 0
    while sent < len(data):
        if sent + size >= len(data):
            kind = state.TRANSFER_END
        else:
            kind = state.TRANSFER_BEGIN if sent == 0 else state.TRANSFER_MIDDLE
        yield pb.Observation(transfer_state=kind, data=data[sent : sent + size])
        sent += size


def observation(model: str) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """The model's observation (geco.v1 keys), the robot's raw observation and its features
    (``hw_to_dataset_features`` of the Meta-World robot: 39 states, or 4 and a 64² camera)."""
    camera = model.endswith("camera")
    dim = 4 if camera else 39
    names = [f"{n}.pos" for n in STATE_NAMES[:dim]]
    state = np.linspace(-0.3, 0.3, dim).astype(np.float32)
    obs: dict[str, Any] = {"observation/state": state, "prompt": PROMPT}
    raw: dict[str, Any] = {n: float(v) for n, v in zip(names, state, strict=True)}
    features: dict[str, Any] = {
        "observation.state": {"dtype": "float32", "shape": (dim,), "names": names}
    }
    if camera:
        frame = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
        obs["observation/images/corner3"] = raw["corner3"] = frame
        features["observation.images.corner3"] = {
            "dtype": "image",
            "shape": (64, 64, 3),
            "names": ["height", "width", "channels"],
            "info": {"video.is_depth_map": False},
        }
    return obs, raw, features


def geco_v1(port: int, model: str, obs: dict[str, Any]) -> tuple[Round, Callable[[], None]]:
    from geco_client.proto.geco.v1 import policy_pb2 as pb
    from geco_client.proto.geco.v1 import policy_pb2_grpc as pb_grpc

    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.PolicyServiceStub(channel)
    arrays = {
        k: pb.Tensor(dtype=v.dtype.name, shape=list(v.shape), data=v.tobytes())
        for k, v in obs.items()
        if not isinstance(v, str)
    }
    request = pb.InferRequest(model=model, observation=arrays, prompt=obs["prompt"])

    def call(_: int) -> object:
        return stub.Infer(request, timeout=60)

    return call, channel.close


@dataclass(frozen=True)
class Rounds:
    """The paths' latencies (ms, by path) and the server's own ms per call of each."""

    ms: dict[str, list[float]]
    server_ms: dict[str, float]


@dataclass
class Transport:
    """The AsyncInference messages and stub (LeRobot's own in a side environment, ours in the
    main one: the same wire) and LeRobot's chunked sender."""

    pb: ModuleType
    stub_class: Any
    send_in_pieces: Callable[[bytes], Iterator[Any]]


def protocol(
    port: int,
    model: str,
    raw: dict[str, Any],
    features: dict[str, Any],
    helpers: ModuleType,
    transport: Transport,
) -> tuple[Round, Callable[[], None]]:
    """``helpers``: LeRobot's helpers module (its ``TimedObservation``, ``RemotePolicyConfig``
    and the ``TimedAction`` the reply unpickles to)."""
    pb = transport.pb
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = transport.stub_class(channel)
    stub.Ready(pb.Empty(), timeout=10)
    setup = helpers.RemotePolicyConfig("act", model, features, CHUNK, "cpu")
    stub.SendPolicyInstructions(pb.PolicySetup(data=pickle.dumps(setup)), timeout=10)
    step = [0]

    def call(_: int) -> object:
        step[0] += 1000  # beyond the last chunk: planned cold, like geco_v1
        waiting = stub.GetActions.future(pb.Empty(), timeout=60)
        obs = helpers.TimedObservation(time.time(), step[0], {**raw, "task": PROMPT}, must_go=True)
        stub.SendObservations(transport.send_in_pieces(pickle.dumps(obs)), timeout=60)
        chunk = pickle.loads(waiting.result().data)  # as the client reads it
        assert len(chunk) == CHUNK
        return chunk

    return call, channel.close


def stock(
    port: int, model: str, raw: dict[str, Any], line: str
) -> tuple[Round, Callable[[], None]]:
    """LeRobot's ``RobotClient`` on the Meta-World robot (its features are ``raw``'s keys)."""
    from lerobot_robot_metaworld import MetaWorldRobotConfig
    from run_robot_client import client_modules

    configs, robot_client = client_modules()
    camera = "corner3" if "corner3" in raw else ""
    robot = MetaWorldRobotConfig(state_dim=4 if camera else 39, camera=camera, image_size=64)
    options: dict[str, Any] = {"verify_robot_cameras": False} if line == "0.3" else {}
    cfg = configs.RobotClientConfig(
        policy_type="act",
        pretrained_name_or_path=model,
        robot=robot,
        actions_per_chunk=CHUNK,
        task=PROMPT,
        server_address=f"127.0.0.1:{port}",
        **options,
    )
    client = robot_client.RobotClient(cfg)
    merged = threading.Event()
    aggregate = client._aggregate_action_queues

    def aggregated(*args: Any, **kwargs: Any) -> None:
        aggregate(*args, **kwargs)
        merged.set()

    client._aggregate_action_queues = aggregated
    if not client.start():
        raise RuntimeError("the stock RobotClient did not start (see its log)")
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    receiver.start()
    client.start_barrier.wait()  # the receiver's own barrier (the control loop's side)
    helpers = sys.modules[type(client.policy_config).__module__]
    step = [0]

    def call(_: int) -> object:
        step[0] += 1000
        merged.clear()
        obs = helpers.TimedObservation(time.time(), step[0], {**raw, "task": PROMPT}, must_go=True)
        if not client.send_observation(obs) or not merged.wait(60):
            raise RuntimeError("the stock RobotClient got no chunk")
        return None

    def close() -> None:
        client.shutdown_event.set()
        client.channel.close()
        receiver.join(timeout=10)
        with contextlib.suppress(Exception):
            client.robot.disconnect()

    return call, close


#: The transport label each path's calls are counted under.
TRANSPORTS = {"geco_v1": "grpc", "protocol": "lerobot", "stock": "lerobot"}


def run(
    paths: dict[str, tuple[Round, Callable[[], None]]],
    requests: int,
    block: int,
    warmup: int,
    http_port: int,
    model: str,
) -> Rounds:
    """The paths' latencies (ms) taking turns in blocks, and the server's own time per call of
    each (its transport's duration sum read around each of its blocks)."""
    clocks = {
        name: {"server": lambda t=TRANSPORTS[name]: server_seconds(http_port, model).get(t, 0.0)}
        for name in paths
    }
    server_ms: dict[str, dict[str, float]] = {}
    try:
        ms = interleaved(
            {k: p[0] for k, p in paths.items()}, requests, block, warmup, clocks, server_ms
        )
    finally:
        for _, close in paths.values():
            close()
    return Rounds(ms, {k: v["server"] for k, v in server_ms.items()})


def side_main(argv: list[str] | None = None) -> int:
    """All three paths with LeRobot's own code (run in a side environment)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--http-port", type=int, required=True)
    parser.add_argument("--grpc-port", type=int, required=True)
    parser.add_argument("--lerobot-port", type=int, required=True)
    parser.add_argument("--model", required=True)
    parser.add_argument("--requests", type=int, required=True)
    parser.add_argument("--block", type=int, required=True)
    parser.add_argument("--warmup", type=int, required=True)
    args = parser.parse_args(argv)
    from run_robot_client import _torchvision_without_c_ops

    keep = _torchvision_without_c_ops()  # noqa: F841  (the library must stay alive)
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import send_bytes_in_chunks

    try:
        from lerobot.async_inference import helpers  # 0.4.x
    except ImportError:
        from lerobot.scripts.server import helpers  # 0.3.x
    line = "0.4" if helpers.__name__.startswith("lerobot.async_inference") else "0.3"
    transport = Transport(
        services_pb2,
        services_pb2_grpc.AsyncInferenceStub,
        lambda data: send_bytes_in_chunks(data, services_pb2.Observation, silent=True),
    )
    obs, raw, features = observation(args.model)
    paths = {
        "geco_v1": geco_v1(args.grpc_port, args.model, obs),
        "protocol": protocol(args.lerobot_port, args.model, raw, features, helpers, transport),
        "stock": stock(args.lerobot_port, args.model, raw, line),
    }
    rounds = run(paths, args.requests, args.block, args.warmup, args.http_port, args.model)
    release = sys.modules["lerobot"].__version__
    figures = {"lerobot": release, "line": line, "ms": rounds.ms, "server_ms": rounds.server_ms}
    print(json.dumps(figures), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(side_main())
