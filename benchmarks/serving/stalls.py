"""Can one client stall the others? A good robot's latency while hostile clients send bodies
shaped to be expensive to decode, yet within the server's caps, on every transport.

The server runs on the bundled ``models/`` (default model ``geco-metaworld-mt10``), one
process on free loopback ports. The good client is a stock openpi
``WebsocketClientPolicy``, one call at a time. Each attack phase measures it alone first (a
baseline of ``--calls`` calls right before: a shared machine drifts), then starts a separate
process of ``--hostile`` (4) threads that send one payload in a loop while the good client
makes ``--calls`` calls, and records how long each hostile request took to be refused.
Payloads (built once, before the clock starts):

- ``http_msgpack_map``   ``POST /v1/models/m/infer`` msgpack: a 10 MB map of 800 000 keys
- ``http_json_numbers``  ``POST /v1/models/m/infer`` JSON: 6 MB, 3 M numbers for one state
- ``ws_map``             a WebSocket frame of 10 MB holding a map of 800 000 keys
- ``oip_json_numbers``   ``POST /v2/models/m/infer`` JSON: 6 MB, 3 M numbers, [1, 39] tensor
- ``oip_binary_header``  OIP binary extension: a valid [1, 39] FP32 + BYTES input, behind a
  JSON header of 12 MB (600 000 ``outputs`` entries)
- ``grpc_map``           ``geco.v1 Infer``: an observation map of 800 000 tensors (10 MB)
- ``grpc_map_fit``       the same, as many entries as fit the server's gRPC receive limit
- ``oip_grpc_inputs``    ``ModelInfer``: 500 000 empty input tensors (1 MB)
- ``oip_grpc_inputs_fit`` the same, as many as fit the receive limit
- ``score_ndjson``       ``POST /v1/models/m/score``: 8 MB of ``{}`` lines (each an error item)
- ``http_small_invalid``, ``grpc_small_invalid``: controls, the cheapest refusals there are (a
  2-byte JSON ``{}``; an empty ``InferRequest``), sent as fast: what the request rate alone
  costs the good client, whatever the body

Where the machine has two cores or more, the server and the good client are pinned to the
first and the attackers to the others (``--no-pin`` not to): the attackers' own CPU is not the
server's cost. ``--pool`` adds an in-process measurement of the decode pool (the event loop's
lag while large bodies decode on it, in a thread, in a thread in pieces).

Per phase: the good client's p50 / p99 / max against the baseline, and the hostile requests'
count, outcomes and refusal latency p50 / p99. Targets: good p99 ≤ 3× baseline p99 and
< 50 ms, every hostile request refused within 50 ms (a hostile request's latency includes
sending its body, and the 25 ms every limit refusal waits). Writes ``results/stalls.json``
and ``results/stalls.md`` (``--append``: add to the runs there, by label).

    python -m benchmarks.serving.stalls --pool                # this checkout
    git worktree add /tmp/before20 1290f7f
    python -m benchmarks.serving.stalls --tree /tmp/before20 --label before --calls 30 --append
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from geco_server.launcher import free_ports, launch, server_command, source_env

ROOT = Path(__file__).resolve().parents[2]
RESULTS = Path(__file__).resolve().parent / "results"
MODEL = "geco-metaworld-mt10"
STATE = "observation/state"
PROMPT = "prompt"
TASK = "reach the goal position"
ATTACKS = (
    "http_msgpack_map",
    "http_json_numbers",
    "ws_map",
    "oip_json_numbers",
    "oip_binary_header",
    "grpc_map",
    "grpc_map_fit",
    "oip_grpc_inputs",
    "oip_grpc_inputs_fit",
    "score_ndjson",
    "http_small_invalid",
    "grpc_small_invalid",
)
TARGET_FACTOR, TARGET_MS = 3.0, 50.0


# --- payloads -------------------------------------------------------------------------------


def big_map(keys: int) -> dict[str, int]:
    return {f"k{i:06d}": i for i in range(keys)}


def payload(attack: str, grpc_limit: int) -> Any:
    """The bytes (or messages) one hostile request sends, built once."""
    import msgpack

    if attack in ("http_msgpack_map", "ws_map"):
        return msgpack.packb(big_map(800_000))
    numbers = b"[" + b"0," * (3_000_000 - 1) + b"0]"
    if attack == "http_json_numbers":
        return b'{"' + STATE.encode() + b'": ' + numbers + b', "prompt": "' + TASK.encode() + b'"}'
    if attack == "oip_json_numbers":
        return (
            b'{"inputs": [{"name": "'
            + STATE.encode()
            + b'", "datatype": "FP32", "shape": [1, 39], "data": '
            + numbers
            + b'}, {"name": "prompt", "datatype": "BYTES", "shape": [1], "data": ["'
            + TASK.encode()
            + b'"]}]}'
        )
    if attack == "oip_binary_header":
        state = np.zeros((1, 39), "<f4").tobytes()
        prompt = len(TASK).to_bytes(4, "little") + TASK.encode()
        header = {
            "inputs": [
                {"name": STATE, "datatype": "FP32", "shape": [1, 39],
                 "parameters": {"binary_data_size": len(state)}},
                {"name": PROMPT, "datatype": "BYTES", "shape": [1],
                 "parameters": {"binary_data_size": len(prompt)}},
            ],
            "outputs": [{"name": "actions"}] * 600_000,
        }  # fmt: skip
        head = json.dumps(header).encode()
        return head, head + state + prompt
    if attack in ("grpc_map", "grpc_map_fit"):
        from geco_client.proto.geco.v1 import policy_pb2 as pb

        entries = 800_000 if attack == "grpc_map" else _fit(grpc_limit, 12)
        message = pb.InferRequest(model=MODEL, prompt=TASK)
        for i in range(entries):
            message.observation[f"{i:06d}"].dtype = ""
        return message.SerializeToString()
    if attack in ("oip_grpc_inputs", "oip_grpc_inputs_fit"):
        from geco_client.proto.inference import grpc_inference_pb2 as ipb

        count = 500_000 if attack == "oip_grpc_inputs" else _fit(grpc_limit, 2)
        message = ipb.ModelInferRequest(model_name=MODEL)
        message.inputs.extend([ipb.ModelInferRequest.InferInputTensor()] * count)
        return message.SerializeToString()
    if attack == "score_ndjson":
        return b"{}\n" * (8_000_000 // 3)
    if attack == "http_small_invalid":
        return b"{}"
    if attack == "grpc_small_invalid":
        from geco_client.proto.geco.v1 import policy_pb2 as pb

        return pb.InferRequest(model=MODEL).SerializeToString()
    raise ValueError(attack)


def _fit(limit: int, per_entry: int) -> int:
    return max(1, (limit - 256) // per_entry)


# --- the hostile process ----------------------------------------------------------------------


def hostile(attack: str, http: int, grpc_port: int, grpc_limit: int, threads: int,
            cpus: set[int], ready: Any, stop: Any, out: Any) -> None:  # fmt: skip
    """``threads`` senders of ``attack`` until ``stop``; puts (latencies_ms, outcomes, note)."""
    import logging

    logging.getLogger("websockets").setLevel(logging.CRITICAL)  # a closed peer is expected
    if cpus:
        os.sched_setaffinity(0, cpus)
    body = payload(attack, grpc_limit)
    latencies: list[float] = []
    outcomes: dict[str, int] = {}
    notes: list[str] = []
    lock = threading.Lock()

    def record(started: float, outcome: str, note: str = "") -> None:
        with lock:
            latencies.append((time.perf_counter() - started) * 1e3)
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
            if note and len(notes) < 1:
                notes.append(note[:200])

    def http_sender(path: str, content: bytes, headers: dict[str, str]) -> None:
        import httpx

        with httpx.Client(base_url=f"http://127.0.0.1:{http}", timeout=60, trust_env=False) as c:
            while not stop.is_set():
                started = time.perf_counter()
                try:
                    response = c.post(path, content=content, headers=headers)
                    record(started, str(response.status_code), response.text)
                except httpx.HTTPError as exc:
                    record(started, type(exc).__name__)
                ready.set()

    def ws_sender() -> None:
        import websockets.exceptions
        import websockets.sync.client as ws_client

        url = f"ws://127.0.0.1:{http}"
        while not stop.is_set():  # a refused frame may close the connection (1009): reconnect
            with ws_client.connect(url, max_size=None, proxy=None, compression=None) as ws:
                ws.recv(timeout=30)
                while not stop.is_set():
                    started = time.perf_counter()
                    try:
                        ws.send(body)
                        reply = ws.recv(timeout=60)
                    except websockets.exceptions.ConnectionClosed as exc:
                        code = exc.rcvd.code if exc.rcvd is not None else "closed"
                        reason = exc.rcvd.reason if exc.rcvd is not None else str(exc)
                        record(started, f"close {code}", reason)
                        ready.set()
                        break
                    kind = "text" if isinstance(reply, str) else "binary"
                    record(started, kind, str(reply)[:200])
                    ready.set()

    def grpc_sender(method: str) -> None:
        import grpc

        options = [("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", -1)]
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}", options=options) as channel:
            call = channel.unary_unary(
                method, request_serializer=lambda b: b, response_deserializer=lambda b: b
            )
            while not stop.is_set():
                started = time.perf_counter()
                try:
                    call(body, timeout=60)
                    record(started, "OK")
                except grpc.RpcError as exc:
                    record(started, exc.code().name, exc.details() or "")
                ready.set()

    infer = f"/v1/models/{MODEL}/infer"
    json_type = {"content-type": "application/json"}
    targets = {
        "http_msgpack_map": lambda: http_sender(
            infer, body, {"content-type": "application/msgpack"}
        ),
        "http_json_numbers": lambda: http_sender(infer, body, json_type),
        "ws_map": ws_sender,
        "oip_json_numbers": lambda: http_sender(f"/v2/models/{MODEL}/infer", body, {}),
        "oip_binary_header": lambda: http_sender(
            f"/v2/models/{MODEL}/infer", body[1],
            {"inference-header-content-length": str(len(body[0]))},
        ),
        "grpc_map": lambda: grpc_sender("/geco.v1.PolicyService/Infer"),
        "grpc_map_fit": lambda: grpc_sender("/geco.v1.PolicyService/Infer"),
        "oip_grpc_inputs": lambda: grpc_sender("/inference.GRPCInferenceService/ModelInfer"),
        "oip_grpc_inputs_fit": lambda: grpc_sender("/inference.GRPCInferenceService/ModelInfer"),
        "score_ndjson": lambda: http_sender(
            f"/v1/models/{MODEL}/score", body, {"content-type": "application/x-ndjson"}
        ),
        "http_small_invalid": lambda: http_sender(infer, body, json_type),
        "grpc_small_invalid": lambda: grpc_sender("/geco.v1.PolicyService/Infer"),
    }  # fmt: skip
    workers = [threading.Thread(target=targets[attack], daemon=True) for _ in range(threads)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(timeout=120)
    size = len(body[1]) if isinstance(body, tuple) else len(body)
    out.put((latencies, outcomes, notes[0] if notes else "", size))


# --- the good client and the phases -----------------------------------------------------------


def good_calls(http: int, calls: int) -> list[float]:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    policy = WebsocketClientPolicy("127.0.0.1", http)
    rng = np.random.default_rng(0)
    latencies = []
    try:
        for _ in range(5):  # warm the connection
            policy.infer({STATE: rng.standard_normal(39).astype(np.float32), PROMPT: TASK})
        for _ in range(calls):
            obs = {STATE: rng.standard_normal(39).astype(np.float32), PROMPT: TASK}
            started = time.perf_counter()
            policy.infer(obs)
            latencies.append((time.perf_counter() - started) * 1e3)
    finally:
        policy._ws.close()
    return latencies


@dataclass(frozen=True)
class Latency:
    """Latencies (ms) of ``n`` calls; no quantiles when ``n`` is 0, NaNs and ``error`` when
    the good client could not run at all. Absent (``None``) fields are left out of the JSON."""

    n: int
    p50: float | None = None
    p99: float | None = None
    max: float | None = None
    error: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass(frozen=True)
class Phase:
    """One attack: the good client's latency alone right before and during it, the hostile
    clients' latency and outcomes, the first answer one of them got, and the target met."""

    payload_bytes: int
    baseline: Latency
    good: Latency
    hostile: Latency
    outcomes: dict[str, int]
    first_answer: str
    met: bool

    def to_json(self) -> dict[str, Any]:
        return {
            **asdict(self),
            **{k: getattr(self, k).to_json() for k in ("baseline", "good", "hostile")},
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Phase:
        return cls(**{**d, **{k: Latency(**d[k]) for k in ("baseline", "good", "hostile")}})


@dataclass(frozen=True)
class StallRun:
    """One run of the attacks on one checkout (an entry of ``stalls.json``); ``baseline``:
    the medians of the phases' baselines; ``pool``: ``pool_effect``'s table, with ``--pool``."""

    label: str
    tree: str
    machine: str
    hostile_clients: int
    calls: int
    grpc_receive_limit: int
    pinned: dict[str, list[int]]
    phases: dict[str, Phase]
    baseline: dict[str, float]
    pool: dict[str, dict[str, float]] | None = None

    def to_json(self) -> dict[str, Any]:
        out = {**asdict(self), "phases": {k: p.to_json() for k, p in self.phases.items()}}
        if self.pool is None:
            del out["pool"]
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> StallRun:
        return cls(**{**d, "phases": {k: Phase.from_json(p) for k, p in d["phases"].items()}})


def stats(values: list[float]) -> Latency:
    if not values:
        return Latency(n=0)
    array = np.asarray(values)
    return Latency(
        n=len(values),
        p50=float(np.percentile(array, 50)),
        p99=float(np.percentile(array, 99)),
        max=float(array.max()),
    )


def start_server(tree: Path, http: int, grpc_port: int, log: Path) -> subprocess.Popen[bytes]:
    """``tree``'s server on the bundled models, ready (or stopped and raised)."""
    flags = ["--default-model", MODEL, "--log-format", "text", "--log-level", "warning"]
    args = server_command(ROOT / "models", http, grpc_port, flags)
    child = launch(args, log, http_port=http, grpc_port=grpc_port, env=source_env(tree), cwd=tree)
    try:
        child.wait_ready(120)
    except RuntimeError:
        child.stop()
        raise
    return child.process


def grpc_receive_limit(tree: Path) -> int:
    """The gRPC receive limit the server under test applies (64 MiB before spec limits)."""
    code = (
        "from geco_server.runtime.repository import load_repository\n"
        "from geco_server.runtime.settings import ServerSettings\n"
        "try:\n"
        "    from geco_server.codec.limits import DecodeLimits\n"
        f"    r = load_repository({str(ROOT / 'models')!r})\n"
        "    print(DecodeLimits.for_models(r.metadata, ServerSettings(), r.default)"
        ".grpc_message_bytes)\n"
        "except ImportError:\n"
        "    print(ServerSettings().max_request_bytes)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=source_env(tree), cwd=tree,
                         capture_output=True, text=True, check=True, timeout=120)  # fmt: skip
    return int(out.stdout.strip().splitlines()[-1])


def run(args: argparse.Namespace) -> StallRun:
    tree = Path(args.tree).resolve()
    http, grpc_port = free_ports(2)
    grpc_limit = grpc_receive_limit(tree)
    log = Path(tempfile.mkdtemp()) / "server.log"
    cpus = sorted(os.sched_getaffinity(0))
    server_cpus, hostile_cpus = set(), set()
    if args.pin and len(cpus) >= 2:
        # The attackers' own CPU is not the server's cost: they run on the other core(s),
        # the server and the good client on the first one.
        server_cpus, hostile_cpus = {cpus[0]}, set(cpus[1:])
        os.sched_setaffinity(0, server_cpus)
    server = start_server(tree, http, grpc_port, log)
    context = mp.get_context("spawn")
    phases: dict[str, Phase] = {}
    try:
        baselines: list[Latency] = []
        for attack in args.attacks:
            if attack.endswith("_fit") and grpc_limit > 16 * 2**20:
                print(f"{attack}: skipped (no spec-derived gRPC limit: it is {attack[:-4]})")
                continue
            # A baseline right before each attack: the machine may drift (other load).
            baseline = stats(good_calls(http, args.calls))
            baselines.append(baseline)
            ready, stop, out = context.Event(), context.Event(), context.Queue()
            process = context.Process(
                target=hostile,
                args=(
                    attack,
                    http,
                    grpc_port,
                    grpc_limit,
                    args.hostile,
                    hostile_cpus,
                    ready,
                    stop,
                    out,
                ),
            )
            process.start()
            if not ready.wait(timeout=120):
                stop.set()
                process.terminate()
                raise RuntimeError(f"{attack}: the hostile clients never got an answer")
            try:
                good = stats(good_calls(http, args.calls))
            except Exception as exc:  # the good client could not even connect (stalled)
                good = Latency(n=0, p50=float("nan"), p99=float("nan"), max=float("nan"),
                               error=f"{type(exc).__name__}: {exc}")  # fmt: skip
            stop.set()
            latencies, outcomes, note, size = out.get(timeout=300)
            process.join(timeout=30)
            refused = stats(latencies)
            assert good.p99 is not None and baseline.p99 is not None, "n > 0 or NaN"
            met = (
                good.p99 <= TARGET_FACTOR * baseline.p99
                and good.p99 < TARGET_MS
                and (attack == "score_ndjson" or (refused.p99 or 0) < TARGET_MS)
            )
            phases[attack] = Phase(payload_bytes=size, baseline=baseline, good=good,
                                   hostile=refused, outcomes=outcomes, first_answer=note,
                                   met=met)  # fmt: skip
            print(f"{attack}: baseline {baseline.to_json()} good {good.to_json()} "
                  f"hostile {refused.to_json()} {outcomes} met={met}\n"
                  f"    {note[:160]}", flush=True)  # fmt: skip
        results = StallRun(
            label=args.label,
            tree=str(tree),
            machine=f"{platform.machine()} {os.cpu_count()} cpus, {platform.python_version()}",
            hostile_clients=args.hostile,
            calls=args.calls,
            grpc_receive_limit=grpc_limit,
            pinned={"server_and_good_client": sorted(server_cpus),
                    "hostile": sorted(hostile_cpus)},
            phases=phases,
            baseline={key: float(np.median([getattr(b, key) for b in baselines]))
                      for key in ("p50", "p99", "max")},
        )  # fmt: skip
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
    return results


# --- the decode pool, in process: does a thread help the loop, given the GIL? ----------------


def pool_effect(repeats: int = 8) -> dict[str, dict[str, float]]:
    """The event loop's lag (a 1 ms ticker's lateness) while large legitimate bodies decode:
    on the loop, in a worker thread in one C call, and in a worker thread in pieces (what the
    server does). A thread cannot make one C call that holds the GIL cheaper for the loop;
    decoding in pieces hands the GIL back between them."""
    import asyncio
    import concurrent.futures
    import functools

    import msgpack

    from geco_client import msgpack_numpy

    rng = np.random.default_rng(0)
    # A scoring upload: 20 000 Meta-World observations as nested lists (~8 MB of msgpack).
    upload = msgpack.packb([{STATE: rng.standard_normal(39).tolist(), PROMPT: TASK}
                            for _ in range(20_000)])  # fmt: skip
    # A camera frame as JSON lists: one 224 x 224 x 3 image (~0.5 MB).
    image = json.dumps({"image": rng.integers(0, 255, (224, 224, 3)).tolist()}).encode()
    pool = concurrent.futures.ThreadPoolExecutor(2)
    whole = functools.partial(msgpack_numpy.unpackb, upload)
    pieces = functools.partial(msgpack_numpy.unpackb, upload, read_size=64 * 1024)
    parse_image = functools.partial(json.loads, image)
    cases = {
        "msgpack 8 MB, on the loop": (None, whole),
        "msgpack 8 MB, thread, one C call": (pool, whole),
        "msgpack 8 MB, thread, 64 KiB pieces": (pool, pieces),
        "JSON image 0.5 MB, on the loop": (None, parse_image),
        "JSON image 0.5 MB, thread": (pool, parse_image),
    }

    async def measure(executor: Any, fn: Any) -> dict[str, float]:
        loop = asyncio.get_running_loop()
        lags: list[float] = []
        done = asyncio.Event()

        async def ticker() -> None:
            while not done.is_set():
                expected = loop.time() + 0.001
                await asyncio.sleep(0.001)
                lags.append((loop.time() - expected) * 1e3)

        tick = asyncio.ensure_future(ticker())
        await asyncio.sleep(0.01)
        started = time.perf_counter()
        for _ in range(repeats):
            if executor is None:
                fn()
                await asyncio.sleep(0)
            else:
                await loop.run_in_executor(executor, fn)
        elapsed = (time.perf_counter() - started) * 1e3 / repeats
        done.set()
        await tick
        return {"decode_ms": elapsed, "lag_p99_ms": float(np.percentile(lags, 99)),
                "lag_max_ms": float(max(lags))}  # fmt: skip

    results = {name: asyncio.run(measure(*case)) for name, case in cases.items()}
    pool.shutdown()
    for name, result in results.items():
        print(f"pool: {name}: {result}", flush=True)
    return results


def markdown(runs: list[StallRun]) -> str:
    lines = ["# One client cannot stall the others", ""]
    for result in runs:
        base = result.baseline
        lines += [
            f"## {result.label} ({result.machine}; {result.hostile_clients} hostile "
            f"clients, {result.calls} good calls a phase; gRPC receive limit "
            f"{result.grpc_receive_limit} bytes)",
            "",
            f"Good client alone (stock openpi WebSocket, one call at a time; median of the "
            f"baselines measured right before each attack): p50 {base['p50']:.1f} ms, p99 "
            f"{base['p99']:.1f} ms, max {base['max']:.1f} ms. Times in ms; the target: good "
            f"p99 ≤ {TARGET_FACTOR:g}× its baseline p99 and < {TARGET_MS:g} ms, hostile p99 "
            f"< {TARGET_MS:g} ms.",
            "",
            "| attack | payload | baseline p50 / p99 | good p50 | good p99 | good max "
            "| hostile n | hostile p50 | hostile p99 | outcomes | target met |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
        ]
        for name, phase in result.phases.items():
            g, h, b = phase.good, phase.hostile, phase.baseline
            h_p50, h_p99 = h.p50 or 0, h.p99 or 0
            if g.error is not None:
                lines.append(
                    f"| {name} | {phase.payload_bytes / 1e6:.2f} MB | {b.p50:.1f} / "
                    f"{b.p99:.1f} | — | — | — | {h.n} | {h_p50:.1f} | "
                    f"{h_p99:.1f} | good client failed: {g.error[:60]} | no |"
                )
                continue
            outcomes = ", ".join(f"{k}×{v}" for k, v in phase.outcomes.items())
            lines.append(
                f"| {name} | {phase.payload_bytes / 1e6:.2f} MB | {b.p50:.1f} / "
                f"{b.p99:.1f} | {g.p50:.1f} | {g.p99:.1f} | {g.max:.1f} | "
                f"{h.n} | {h_p50:.1f} | {h_p99:.1f} | "
                f"{outcomes} | {'yes' if phase.met else 'no'} |"
            )
        if result.pool:
            lines += [
                "",
                "The event loop's lag (a 1 ms ticker) while large legitimate bodies decode "
                "(in process, no server):",
                "",
                "| decode | decode ms | loop lag p99 ms | loop lag max ms |",
                "|---|---:|---:|---:|",
            ]
            for name, r in result.pool.items():
                lines.append(
                    f"| {name} | {r['decode_ms']:.1f} | {r['lag_p99_ms']:.1f} | "
                    f"{r['lag_max_ms']:.1f} |"
                )
        lines.append("")
        lines.append("First answer to a hostile request, per attack:")
        lines.append("")
        for name, phase in result.phases.items():
            lines.append(f"- `{name}`: {phase.first_answer[:160]!r}")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", default=str(ROOT), help="checkout to run the server from")
    parser.add_argument("--label", default="after")
    parser.add_argument("--calls", type=int, default=200, help="good calls per phase")
    parser.add_argument("--hostile", type=int, default=4, help="hostile clients per attack")
    parser.add_argument("--attacks", nargs="*", default=list(ATTACKS), choices=ATTACKS)
    parser.add_argument("--out", default=str(RESULTS / "stalls.json"))
    parser.add_argument("--append", action="store_true", help="add to the runs in --out")
    parser.add_argument("--pool", action="store_true", help="also measure the decode pool")
    parser.add_argument(
        "--no-pin", dest="pin", action="store_false",
        help="do not pin the server + good client and the attackers to different cores",
    )  # fmt: skip
    args = parser.parse_args()
    result = run(args)
    if args.pool:
        result = replace(result, pool=pool_effect())
    out = Path(args.out)
    runs = []
    if args.append and out.exists():
        runs = [StallRun.from_json(r) for r in json.loads(out.read_text())]
        runs = [r for r in runs if r.label != args.label]
    runs.append(result)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps([r.to_json() for r in runs], indent=2) + "\n")
    out.with_suffix(".md").write_text(markdown(runs))
    print(f"wrote {out} and {out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
