"""What LeRobot's protocol adds over a ``geco.v1`` gRPC call, for the same observation.

One server (``--lerobot-port``), one model, the two paths taking turns in blocks:

- ``geco_v1``: ``PolicyService.Infer`` of the observation (the request built once);
- ``lerobot``: what a stock ``RobotClient`` does per chunk: ``pickle.dumps`` of its
  ``TimedObservation`` (must_go, a new timestep each time, so every call is planned cold, like
  ``geco_v1``'s), ``SendObservations`` in one ``TRANSFER_END`` piece while its ``GetActions``
  long-poll is already waiting, then ``pickle.loads`` of the ``list[TimedAction]`` reply
  (LeRobot's classes as ``tests/lerobot/peer_classes.py`` writes them; real torch tensors).

Prints p50/p90/p99 of both and the p50 difference (the target: at most 2 ms), and the server's
own time per call of each path (``geco_request_duration_seconds`` sums of its transport: the
LeRobot path's two calls, the long-poll's wait excluded), which tells the server's share from
the client's (the stock client starts a thread per ``SendObservations`` to read its pieces and
takes ``GetActions``' answer on another). Noise seeds are the server's own on both paths.
Run on a quiet machine, or read the difference, not the absolute figures::

    python -m benchmarks.serving.lerobot_overhead [--requests 400] [--model geco-metaworld-mt10]
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import tempfile
import urllib.request
from pathlib import Path
from typing import Any

import grpc
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from benchmarks.serving.common import ROOT, interleaved, summarize
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc as pb_grpc
from geco_client.proto.lerobot import services_pb2, services_pb2_grpc
from geco_server.launcher import free_ports, launch, server_command, source_env

sys.path.insert(0, str(ROOT / "tests" / "lerobot"))
from peer_classes import installed  # LeRobot's message classes, for pickling

TARGET_MS = 2.0
HELPERS = "lerobot.async_inference.helpers"
PROMPT = "close the drawer"


def _observation(model: str) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """The model's observation (geco.v1 keys), the robot's raw observation and its features."""
    state = np.linspace(-0.3, 0.3, 39).astype(np.float32)
    names = [f"s{i}.pos" for i in range(39)]
    obs: dict[str, Any] = {"observation/state": state, "prompt": PROMPT}
    raw: dict[str, Any] = {n: float(v) for n, v in zip(names, state, strict=True)}
    features: dict[str, Any] = {
        "observation.state": {"dtype": "float32", "shape": (39,), "names": names}
    }
    if model.endswith("camera"):
        frame = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
        obs = {
            "observation/state": state[:4],
            "prompt": PROMPT,
            "observation/images/corner3": frame,
        }
        raw = {n: float(v) for n, v in zip(names[:4], state[:4], strict=True)}
        raw["corner3"] = frame
        features = {
            "observation.state": {"dtype": "float32", "shape": (4,), "names": names[:4]},
            "observation.images.corner3": {
                "dtype": "image",
                "shape": (64, 64, 3),
                "names": ["height", "width", "channels"],
            },
        }
    return obs, raw, features


def _tensor(array: np.ndarray) -> pb.Tensor:
    return pb.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=array.tobytes())


def geco_v1(port: int, model: str, obs: dict[str, Any]) -> tuple[Any, Any]:
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.PolicyServiceStub(channel)
    arrays = {k: _tensor(v) for k, v in obs.items() if not isinstance(v, str)}
    request = pb.InferRequest(model=model, observation=arrays, prompt=obs["prompt"])

    def call(_: int) -> object:
        return stub.Infer(request, timeout=60)

    return call, channel.close


def lerobot(
    port: int, model: str, raw: dict[str, Any], features: dict[str, Any], helpers: Any
) -> tuple[Any, Any]:
    """``helpers``: LeRobot's helpers module, importable while the calls run."""
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = services_pb2_grpc.AsyncInferenceStub(channel)
    stub.Ready(services_pb2.Empty(), timeout=10)
    setup = helpers.RemotePolicyConfig("act", model, features, 8, "cpu")
    stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(setup)), timeout=10)
    step = [0]

    def call(_: int) -> object:
        step[0] += 1000  # beyond the last chunk: planned cold, like geco_v1
        with installed() as modules:
            waiting = stub.GetActions.future(services_pb2.Empty(), timeout=60)
            observation = modules["lerobot.async_inference.helpers"].TimedObservation(
                1000.0, step[0], {**raw, "task": PROMPT}, must_go=True
            )
            piece = services_pb2.Observation(
                transfer_state=services_pb2.TransferState.TRANSFER_END,
                data=pickle.dumps(observation),
            )
            stub.SendObservations(iter([piece]), timeout=60)
            chunk = pickle.loads(waiting.result().data)  # as the client reads it
        assert len(chunk) == 8
        return chunk

    return call, channel.close


def server_seconds(http_port: int, model: str) -> dict[str, float]:
    """``geco_request_duration_seconds_sum`` of ``model`` by transport, so far."""
    with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/metrics", timeout=10) as reply:
        text = reply.read().decode()
    out: dict[str, float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if (
                sample.name == "geco_request_duration_seconds_sum"
                and sample.labels.get("model") == model
            ):
                out[sample.labels["transport"]] = sample.value
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=400, help="per path")
    parser.add_argument("--block", type=int, default=20, help="calls per turn")
    parser.add_argument("--warmup", type=int, default=30)
    parser.add_argument("--model", default="geco-metaworld-mt10")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    http_port, grpc_port, lerobot_port = free_ports(3)
    flags = ["--threads", "1", "--log-level", "warning", "--log-format", "text",
             "--lerobot-port", str(lerobot_port)]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        child = launch(
            server_command(ROOT / "models", http_port, grpc_port, flags),
            Path(tmp) / "server.log",
            http_port=http_port,
            grpc_port=grpc_port,
            env=source_env(ROOT),
        )
        try:
            with installed() as modules:
                child.wait_ready()
                obs, raw, features = _observation(args.model)
                made = {
                    "geco_v1": geco_v1(grpc_port, args.model, obs),
                    "lerobot": lerobot(lerobot_port, args.model, raw, features, modules[HELPERS]),
                }
                before = server_seconds(http_port, args.model)
                ms = interleaved(
                    {k: c[0] for k, c in made.items()}, args.requests, args.block, args.warmup
                )
                after = server_seconds(http_port, args.model)
                for _, close in made.values():
                    close()
        finally:
            child.stop()
    summary = {name: summarize(values) for name, values in ms.items()}
    added = round(summary["lerobot"]["p50_ms"] - summary["geco_v1"]["p50_ms"], 3)
    print(
        f"model {args.model}, {args.requests} calls per path, interleaved in blocks of {args.block}"
    )
    print(f"{'path':10s} {'p50 ms':>8s} {'p90 ms':>8s} {'p99 ms':>8s} {'mean ms':>8s}")
    for name, s in summary.items():
        figures = " ".join(f"{s[k]:8.3f}" for k in ("p50_ms", "p90_ms", "p99_ms", "mean_ms"))
        print(f"{name:10s} {figures}")
    calls = args.requests + args.warmup
    server_ms = {
        name: round((after.get(t, 0.0) - before.get(t, 0.0)) / calls * 1e3, 3)
        for name, t in (("geco_v1", "grpc"), ("lerobot", "lerobot"))
    }
    print(
        f"server time per call: geco_v1 {server_ms['geco_v1']:.3f} ms, lerobot "
        f"{server_ms['lerobot']:.3f} ms (SendObservations + GetActions)"
    )
    verdict = "within" if added <= TARGET_MS else "OVER"
    print(
        f"added by LeRobot's protocol at p50: {added:.3f} ms ({verdict} the {TARGET_MS} ms target)"
    )
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "model": args.model,
                    "paths": summary,
                    "added_p50_ms": added,
                    "server_ms_per_call": server_ms,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
