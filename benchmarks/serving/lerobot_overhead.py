"""What LeRobot's protocol adds over a ``geco.v1`` gRPC call, for the same observation.

One server (``--lerobot-port``), one model, three paths taking turns in blocks
(``lerobot_rounds.py`` says exactly what each times):

- ``geco_v1``: ``PolicyService.Infer`` of the observation;
- ``protocol``: LeRobot's own messages pickled as the stock client pickles them, driven
  directly over gRPC: ``SendObservations`` with the ``GetActions`` long-poll already waiting,
  then ``pickle.loads`` of the ``list[TimedAction]`` (real torch tensors). ``protocol −
  geco_v1`` is what serving LeRobot's protocol adds (the target: at most 2 ms at p50);
- ``stock``: the same observation through LeRobot's own ``RobotClient`` (``send_observation``
  until its action-receiver thread has merged the chunk). ``stock − protocol`` is the stock
  client's own machinery (its logging, its receiver thread's hand-off), not the server's.

By default all three run in LeRobot's side environment of ``--lerobot`` (0.4: ``make
lerobot-async-venv``, 0.3: ``make lerobot03-async-venv``) with LeRobot's own classes and
transport. Without it, or with ``--in-process``, ``geco_v1`` and ``protocol`` run here with
LeRobot's classes as ``lerobot_peer`` writes them, and ``stock`` is left out.

Also printed: the server's own time per call of each path (``geco_request_duration_seconds``
of its transport, read around each block; ``GetActions``' wait for the observation is not in
it). Noise seeds are the server's own on every path. Run on a quiet machine, or read the
differences, not the absolute figures::

    python -m benchmarks.serving.lerobot_overhead [--requests 400] [--lerobot 0.3] [--in-process]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from benchmarks.serving import lerobot_rounds
from benchmarks.serving.common import ROOT, summarize
from benchmarks.serving.lerobot_peer import installed
from benchmarks.serving.lerobot_side import SIDES, Side, side_env
from geco_server.launcher import free_ports, launch, server_command, source_env

TARGET_MS = 2.0
PATHS = ("geco_v1", "protocol", "stock")


def in_process(ports: tuple[int, int, int], args: argparse.Namespace) -> dict[str, Any]:
    """``geco_v1`` and ``protocol`` in this process (LeRobot's classes from ``lerobot_peer``)."""
    from geco_client.proto.lerobot import services_pb2, services_pb2_grpc

    http_port, grpc_port, lerobot_port = ports
    transport = lerobot_rounds.Transport(
        services_pb2,
        services_pb2_grpc.AsyncInferenceStub,
        lambda data: lerobot_rounds.lerobot_pieces(services_pb2, data),
    )
    obs, raw, features = lerobot_rounds.observation(args.model)
    with installed() as modules:
        helpers = modules[SIDES[args.lerobot].helpers]
        paths = {
            "geco_v1": lerobot_rounds.geco_v1(grpc_port, args.model, obs),
            "protocol": lerobot_rounds.protocol(
                lerobot_port, args.model, raw, features, helpers, transport
            ),
        }
        figures = lerobot_rounds.run(
            paths, args.requests, args.block, args.warmup, http_port, args.model
        )
    return {"lerobot": f"{args.lerobot}.x classes (lerobot_peer)", **figures}


def in_side(
    side: Side, ports: tuple[int, int, int], args: argparse.Namespace, workdir: Path
) -> dict[str, Any]:
    """All three paths in the side environment (its stock client's ``logs/`` in ``workdir``)."""
    http_port, grpc_port, lerobot_port = ports
    env = side_env()
    env["PYTHONPATH"] = os.pathsep.join(str(ROOT / p) for p in ("", "client", "tests/lerobot"))
    command = [
        str(side.python), "-m", "benchmarks.serving.lerobot_rounds",
        "--http-port", str(http_port), "--grpc-port", str(grpc_port),
        "--lerobot-port", str(lerobot_port), "--model", args.model,
        "--requests", str(args.requests), "--block", str(args.block),
        "--warmup", str(args.warmup),
    ]  # fmt: skip
    done = subprocess.run(
        command, cwd=workdir, env=env, capture_output=True, text=True, timeout=3600
    )
    if done.returncode != 0:
        raise RuntimeError(f"the side environment's rounds failed:\n{done.stderr[-4000:]}")
    figures: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return figures


def report(figures: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    summary = {name: summarize(ms) for name, ms in figures["ms"].items()}
    print(
        f"model {args.model}, LeRobot {figures['lerobot']}, {args.requests} calls per path, "
        f"interleaved in blocks of {args.block}"
    )
    heads = " ".join(f"{h:>8s}" for h in ("p50 ms", "p90 ms", "p99 ms", "mean ms"))
    print(f"{'path':10s} {heads} {'server ms':>9s}")
    for name, s in summary.items():
        figures_ = " ".join(f"{s[k]:8.3f}" for k in ("p50_ms", "p90_ms", "p99_ms", "mean_ms"))
        print(f"{name:10s} {figures_} {figures['server_ms'][name]:9.3f}")
    differences: dict[str, dict[str, float]] = {}
    for later, earlier in (("protocol", "geco_v1"), ("stock", "protocol"), ("stock", "geco_v1")):
        if later in summary and earlier in summary:
            differences[f"{later}-{earlier}"] = {
                q: round(summary[later][f"{q}_ms"] - summary[earlier][f"{q}_ms"], 3)
                for q in ("p50", "p99")
            }
            differences[f"{later}-{earlier}"]["server_ms"] = round(
                figures["server_ms"][later] - figures["server_ms"][earlier], 3
            )
    for name, d in differences.items():
        print(
            f"{name:18s} p50 {d['p50']:+7.3f} ms   p99 {d['p99']:+7.3f} ms   "
            f"server time {d['server_ms']:+7.3f} ms"
        )
    added = differences["protocol-geco_v1"]["p50"]
    verdict = "within" if added <= TARGET_MS else "OVER"
    print(
        f"added by serving LeRobot's protocol at p50: {added:.3f} ms "
        f"({verdict} the {TARGET_MS} ms target)"
    )
    return {
        "model": args.model,
        "lerobot": figures["lerobot"],
        "paths": summary,
        "server_ms_per_call": figures["server_ms"],
        "differences": differences,
        "added_p50_ms": added,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=400, help="per path")
    parser.add_argument("--block", type=int, default=20, help="calls per turn")
    parser.add_argument("--warmup", type=int, default=30)
    parser.add_argument("--model", default="geco-metaworld-mt10")
    parser.add_argument("--lerobot", choices=sorted(SIDES), default="0.4", help="release line")
    parser.add_argument(
        "--in-process", action="store_true", help="no side environment: geco_v1 and protocol"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    side = SIDES[args.lerobot]
    if not args.in_process and not side.present:
        print(f"{side.absent_reason()}; the stock path is left out", file=sys.stderr)
        args.in_process = True
    ports = free_ports(3)
    http_port, grpc_port, lerobot_port = ports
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
            child.wait_ready()
            if args.in_process:
                figures = in_process(ports, args)
            else:
                figures = in_side(side, ports, args, Path(tmp))
        finally:
            child.stop()
    result = report(figures, args)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
