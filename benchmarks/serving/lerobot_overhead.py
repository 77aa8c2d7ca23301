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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from benchmarks.serving import lerobot_rounds
from benchmarks.serving.common import ROOT, LatencySummary, summarize
from benchmarks.serving.lerobot_peer import installed
from benchmarks.serving.lerobot_side import SIDES, Side, side_env
from geco_server.launcher import free_ports, launch, server_command, source_env

TARGET_MS = 2.0
PATHS = ("geco_v1", "protocol", "stock")


@dataclass(frozen=True)
class Measured:
    """The rounds, and whose LeRobot classes made them (a release, or ``lerobot_peer``'s)."""

    lerobot: str
    rounds: lerobot_rounds.Rounds


@dataclass(frozen=True)
class Difference:
    """A later path less an earlier one: p50 and p99 (ms), the server's own ms per call."""

    p50: float
    p99: float
    server_ms: float


@dataclass(frozen=True)
class LeRobotOverhead:
    """What ``--json`` writes: each path's latency and server ms per call, the differences
    (``LATER-EARLIER``) and what LeRobot's protocol adds at p50."""

    model: str
    lerobot: str
    paths: dict[str, LatencySummary]
    server_ms_per_call: dict[str, float]
    differences: dict[str, Difference]
    added_p50_ms: float

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["paths"] = {name: s.to_json() for name, s in self.paths.items()}
        return out


def in_process(ports: tuple[int, int, int], args: argparse.Namespace) -> Measured:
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
        rounds = lerobot_rounds.run(
            paths, args.requests, args.block, args.warmup, http_port, args.model
        )
    return Measured(f"{args.lerobot}.x classes (lerobot_peer)", rounds)


def in_side(
    side: Side, ports: tuple[int, int, int], args: argparse.Namespace, workdir: Path
) -> Measured:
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
    # The side environment's last line: {"lerobot", "line", "ms", "server_ms"} (side_main).
    printed = json.loads(done.stdout.strip().splitlines()[-1])
    return Measured(printed["lerobot"], lerobot_rounds.Rounds(printed["ms"], printed["server_ms"]))


def report(measured: Measured, args: argparse.Namespace) -> LeRobotOverhead:
    summary = {name: summarize(ms) for name, ms in measured.rounds.ms.items()}
    server_ms = measured.rounds.server_ms
    print(
        f"model {args.model}, LeRobot {measured.lerobot}, {args.requests} calls per path, "
        f"interleaved in blocks of {args.block}"
    )
    heads = " ".join(f"{h:>8s}" for h in ("p50 ms", "p90 ms", "p99 ms", "mean ms"))
    print(f"{'path':10s} {heads} {'server ms':>9s}")
    for name, s in summary.items():
        figures_ = " ".join(f"{q:8.3f}" for q in (s.p50_ms, s.p90_ms, s.p99_ms, s.mean_ms))
        print(f"{name:10s} {figures_} {server_ms[name]:9.3f}")
    differences: dict[str, Difference] = {}
    for later, earlier in (("protocol", "geco_v1"), ("stock", "protocol"), ("stock", "geco_v1")):
        if later in summary and earlier in summary:
            a, b = summary[later], summary[earlier]
            differences[f"{later}-{earlier}"] = Difference(
                p50=round(a.p50_ms - b.p50_ms, 3),
                p99=round(a.p99_ms - b.p99_ms, 3),
                server_ms=round(server_ms[later] - server_ms[earlier], 3),
            )
    for name, d in differences.items():
        print(
            f"{name:18s} p50 {d.p50:+7.3f} ms   p99 {d.p99:+7.3f} ms   "
            f"server time {d.server_ms:+7.3f} ms"
        )
    added = differences["protocol-geco_v1"].p50
    verdict = "within" if added <= TARGET_MS else "OVER"
    print(
        f"added by serving LeRobot's protocol at p50: {added:.3f} ms "
        f"({verdict} the {TARGET_MS} ms target)"
    )
    return LeRobotOverhead(
        model=args.model,
        lerobot=measured.lerobot,
        paths=summary,
        server_ms_per_call=server_ms,
        differences=differences,
        added_p50_ms=added,
    )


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
    http_port, grpc_port, lerobot_port = free_ports(3)
    ports = (http_port, grpc_port, lerobot_port)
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
                measured = in_process(ports, args)
            else:
                measured = in_side(side, ports, args, Path(tmp))
        finally:
            child.stop()
    result = report(measured, args)
    if args.json:
        args.json.write_text(json.dumps(result.to_json(), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
