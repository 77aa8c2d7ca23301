"""Section 7: on the wire — bytes per call and latency, raw against encoded camera images.

The three-camera 224×224 model (``geco-image-3cam``, random weights) on camera-like frames
(``image_decode.scene``: gradients, objects, sensor noise), each image sent raw, as JPEG at
quality 90 and 50, or as PNG, encoded by the client on every call (the robot pays for it), on
every transport: WebSocket and HTTP msgpack and gRPC ``geco.v1`` through ``geco_client``, the
Open Inference Protocol's gRPC ``ModelInfer`` with ``BYTES`` images. Two links:

- **loopback**, straight to the server;
- **constrained**: a rate-limited relay (``relay.py``: token bucket on bytes, delay line) on
  127.0.0.1 between client and server, 50 Mbit/s each way with 5 ms one-way delay — a robot's
  WiFi link.

Variants take turns in blocks (``common.interleaved``, same seeds). Bytes per call are what
the relay carried each way (TCP payload: framing and headers included), averaged over calls.
The issue's target: on the constrained link JPEG cuts the three-camera p50 by ≥ 5× against
raw.

Part of ``run.py``; on its own: ``python -m benchmarks.serving.wire [--quick] [--requests N]``
prints the table and writes ``results/wire.json`` and ``results/wire.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import grpc
import numpy as np

import geco_client
from benchmarks.serving import relay
from benchmarks.serving.common import ROOT, LatencySummary, interleaved, ratio, summarize
from benchmarks.serving.image_decode import scene
from geco_client.images import encode_image
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb
from geco_client.proto.inference import grpc_inference_pb2_grpc as oip_grpc

TRANSPORTS = ("websocket", "http_msgpack", "grpc", "oip_grpc")
#: name → (encoding, JPEG quality)
ENCODINGS = {"raw": ("raw", 90), "jpeg90": ("jpeg", 90), "jpeg50": ("jpeg", 50), "png": ("png", 90)}
LINKS = {"loopback": None, "constrained": (50.0, 5.0)}  # (Mbit/s, one-way delay ms)
LABELS = {
    "websocket": "WebSocket",
    "http_msgpack": "HTTP msgpack",
    "grpc": "gRPC geco.v1",
    "oip_grpc": "OIP gRPC (BYTES)",
}
TARGET_RATIO = 5.0
Client = tuple[Callable[[int], object], Callable[[], None]]


@dataclass(frozen=True)
class Link:
    """A constrained link's shape: the rate each way and the one-way delay."""

    mbit_s: float
    one_way_delay_ms: float


@dataclass(frozen=True)
class WireRow:
    """One transport × encoding on one link: latency quantiles (``common.summarize``); through
    the relay also bytes per call each way; on the constrained link also the p50 against raw,
    the link's share of the p50 (``link_ms``) and that share against raw's. Absent: ``None``,
    left out of the JSON."""

    latency: LatencySummary
    request_bytes: int | None = None
    reply_bytes: int | None = None
    p50_vs_raw: float | None = None
    link_ms: float | None = None
    link_vs_raw: float | None = None

    def to_json(self) -> dict[str, Any]:
        extra = {f.name: getattr(self, f.name) for f in fields(self)[1:]}
        return self.latency.to_json() | {k: v for k, v in extra.items() if v is not None}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> WireRow:
        extra = {f.name: d.get(f.name) for f in fields(cls)[1:]}
        return cls(LatencySummary.from_json(d), **extra)


@dataclass(frozen=True)
class WireSection:
    """Section 7's results: rows keyed ``transport/encoding`` per link; ``wall_s`` and
    ``command`` only when run on its own (``main``)."""

    model: str
    requests: int
    links: dict[str, Link | None]
    raw_image_bytes: int
    loopback: dict[str, WireRow]
    constrained: dict[str, WireRow]
    wall_s: float | None = None
    command: str | None = None

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["loopback"] = {k: r.to_json() for k, r in self.loopback.items()}
        out["constrained"] = {k: r.to_json() for k, r in self.constrained.items()}
        for key in ("wall_s", "command"):
            if out[key] is None:
                del out[key]
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> WireSection:
        return cls(**{
            **d,
            "links": {k: None if v is None else Link(**v) for k, v in d["links"].items()},
            "loopback": {k: WireRow.from_json(r) for k, r in d["loopback"].items()},
            "constrained": {k: WireRow.from_json(r) for k, r in d["constrained"].items()},
        })  # fmt: skip


def observation(cfg: Any) -> dict[str, Any]:
    """The model's neutral observation with a camera-like frame in every view."""
    from geco_server.runtime.warmup import neutral_observation

    obs = neutral_observation(cfg)
    for i, feature in enumerate(f for f in cfg.observation.features if f.kind == "image"):
        obs[feature.key] = scene(seed=i, size=feature.shape[0])
    return obs


def warmup_calls(profile: Any) -> int:
    return 1 if profile.name == "quick" else 3


def _geco_client(url: str, obs: dict[str, Any], encoding: str, quality: int) -> Client:
    policy = geco_client.connect(url, timeout=60, image_encoding=encoding, quality=quality)

    def call(seed: int) -> object:
        return policy.infer({**obs, "seed": seed})

    return call, policy.close


def _oip_client(port: int, model: str, obs: dict[str, Any], encoding: str, quality: int) -> Client:
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=[
        ("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)
    ])  # fmt: skip
    stub = oip_grpc.GRPCInferenceServiceStub(channel)

    def call(seed: int) -> object:
        request = oip_pb.ModelInferRequest(model_name=model)
        for key, value in obs.items():
            if isinstance(value, str):
                data = value.encode()
                request.inputs.add(name=key, datatype="BYTES", shape=[1])
                request.raw_input_contents.append(len(data).to_bytes(4, "little") + data)
            elif value.dtype == np.uint8 and encoding != "raw":
                data = encode_image(value, encoding, quality)
                request.inputs.add(name=key, datatype="BYTES", shape=[1])
                request.raw_input_contents.append(len(data).to_bytes(4, "little") + data)
            else:
                a = np.ascontiguousarray(value)
                datatype = {"float32": "FP32", "uint8": "UINT8"}[a.dtype.name]
                request.inputs.add(name=key, datatype=datatype, shape=[1, *a.shape])
                request.raw_input_contents.append(a.tobytes())
        request.parameters["seed"].int64_param = seed
        return stub.ModelInfer(request, timeout=60)

    return call, channel.close


def client(
    transport: str, http_port: int, grpc_port: int, model: str, obs: dict[str, Any], name: str
) -> Client:
    encoding, quality = ENCODINGS[name]
    if transport == "websocket":
        return _geco_client(f"ws://127.0.0.1:{http_port}", obs, encoding, quality)
    if transport == "http_msgpack":
        return _geco_client(f"http://127.0.0.1:{http_port}/{model}", obs, encoding, quality)
    if transport == "grpc":
        return _geco_client(f"grpc://127.0.0.1:{grpc_port}/{model}", obs, encoding, quality)
    return _oip_client(grpc_port, model, obs, encoding, quality)


def _settled(relays: list[relay.Relay], timeout_s: float = 2.0) -> tuple[int, int]:
    """The relays' byte counts once they stop moving (the last chunk's count lands just after
    the client has read it)."""
    deadline = time.monotonic() + timeout_s
    last = (-1, -1)
    while time.monotonic() < deadline:
        now = tuple(map(sum, zip(*(r.bytes() for r in relays), strict=True)))
        if now == last:
            break
        last = now  # type: ignore[assignment]
        time.sleep(0.05)
    return last


def measure_link(
    link: str, http_port: int, grpc_port: int, model: str, obs: dict[str, Any],
    requests: int, block: int, warmup: int,
) -> dict[str, WireRow]:  # fmt: skip
    shape = LINKS[link]
    relays: list[relay.Relay] = []
    if shape is not None:
        relays = [relay.start(p, *shape) for p in (http_port, grpc_port)]
        http_port, grpc_port = relays[0].port, relays[1].port
    made: dict[str, Client] = {}
    try:
        for transport in TRANSPORTS:
            for name in ENCODINGS:
                made[f"{transport}/{name}"] = client(
                    transport, http_port, grpc_port, model, obs, name
                )
        calls = {k: c[0] for k, c in made.items()}
        ms = interleaved(calls, requests, block, warmup)
        out: dict[str, WireRow] = {}
        for key, call in calls.items():
            row = WireRow(summarize(ms[key]))
            if relays:  # bytes per call, measured on their own (3 calls)
                before = _settled(relays)
                for i in range(3):
                    call(10**7 + i)
                after = _settled(relays)
                row = replace(
                    row,
                    request_bytes=round((after[0] - before[0]) / 3),
                    reply_bytes=round((after[1] - before[1]) / 3),
                )
            out[key] = row
        return out
    finally:
        for _, close in made.values():
            close()
        for r in relays:
            r.stop()


def measure(requests: int, block: int, warmup: int, http_port: int, grpc_port: int,
            model: str, obs: dict[str, Any]) -> WireSection:  # fmt: skip
    rows = {link: measure_link(link, http_port, grpc_port, model, obs, requests, block, warmup)
            for link in LINKS}  # fmt: skip
    constrained, near = dict(rows["constrained"]), rows["loopback"]
    for transport in TRANSPORTS:
        raw = constrained[f"{transport}/raw"]
        raw_link = raw.latency.p50_ms - near[f"{transport}/raw"].latency.p50_ms
        for name in ENCODINGS:
            key = f"{transport}/{name}"
            row = constrained[key]
            # What the link adds: the constrained p50 less the same variant's loopback p50.
            link_ms = round(row.latency.p50_ms - near[key].latency.p50_ms, 3)
            constrained[key] = replace(
                row,
                p50_vs_raw=ratio(raw.latency.p50_ms, row.latency.p50_ms),
                link_ms=link_ms,
                link_vs_raw=ratio(raw_link, link_ms),
            )
    return WireSection(
        model=model,
        requests=requests,
        links={k: None if v is None else Link(*v) for k, v in LINKS.items()},
        raw_image_bytes=int(sum(np.asarray(v).nbytes for v in obs.values()
                                if isinstance(v, np.ndarray) and v.dtype == np.uint8)),
        loopback=near,
        constrained=constrained,
    )  # fmt: skip


def targets(section: WireSection) -> list[tuple[str, bool, str]]:
    rows = []
    for transport in TRANSPORTS:
        raw = section.constrained[f"{transport}/raw"]
        for name in ("jpeg90", "jpeg50"):
            row = section.constrained[f"{transport}/{name}"]
            cut = row.p50_vs_raw
            assert cut is not None, "a constrained row has its p50 against raw"
            rows.append((
                f"{LABELS[transport]}: {name} cuts the constrained p50 ≥ {TARGET_RATIO:g}× vs raw",
                cut >= TARGET_RATIO,
                f"{cut}× ({raw.latency.p50_ms} → {row.latency.p50_ms} ms); the link's share "
                f"{row.link_vs_raw}× ({raw.link_ms} → {row.link_ms} ms)",
            ))  # fmt: skip
    return rows


def markdown(section: WireSection) -> list[str]:
    link = section.links["constrained"]
    assert link is not None, "the constrained link has a shape"
    lines = [
        f"## 7. On the wire: raw against encoded images (`{section.model}`)",
        "",
        f"Three 224×224×3 views ({section.raw_image_bytes} bytes of pixels a call), encoded "
        "by the client on every call. **constrained**: through a relay on 127.0.0.1 at "
        f"{link.mbit_s:g} Mbit/s each way, {link.one_way_delay_ms:g} ms one-way delay; "
        "bytes per call are what it carried (headers and framing included). "
        f"{section.requests} requests per row, variants taking turns, same seeds. The link's "
        "share is the constrained p50 less the same row's loopback p50 (transfer and delay; "
        "the model's compute is the rest).",
        "",
        "| transport | images | request bytes | reply bytes | loopback p50 ms | loopback p99 ms "
        "| constrained p50 ms | constrained p99 ms | p50 vs raw | link's p50 share ms "
        "| link's share vs raw |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for transport in TRANSPORTS:
        for name in ENCODINGS:
            key = f"{transport}/{name}"
            near, far = section.loopback[key], section.constrained[key]
            sent = "" if far.request_bytes is None else far.request_bytes
            got = "" if far.reply_bytes is None else far.reply_bytes
            lines.append(
                f"| {LABELS[transport]} | {name} | {sent} | {got} | {near.latency.p50_ms} | "
                f"{near.latency.p99_ms} | {far.latency.p50_ms} | {far.latency.p99_ms} | "
                f"{far.p50_vs_raw}× | {far.link_ms} | {far.link_vs_raw}× |"
            )
    lines += ["", "| target | met | measured |", "|---|---|---|"]
    for target, met, figures in targets(section):
        lines.append(f"| {target} | {'yes' if met else '**no**'} | {figures} |")
    return lines


def main() -> None:
    from benchmarks.serving.common import FULL, QUICK
    from benchmarks.serving.models import image_repository
    from benchmarks.serving.servers import Launcher
    from geco.checkpoint import load_config

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke test: tiny counts")
    parser.add_argument("--requests", type=int, default=None, help="per row (full: 40)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks/serving/results"))
    args = parser.parse_args()
    profile = QUICK if args.quick else FULL
    requests = args.requests or profile.wire_requests
    block, warmup = min(profile.block, requests), warmup_calls(profile)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="geco-bench-wire-") as work:
        repo = image_repository(Path(work))
        (folder,) = [p for p in repo.iterdir() if p.is_dir()]
        with Launcher(Path(work), 1, "cpu") as launch:
            launch.geco("image-wire", repo, "iteration")
            (server,) = launch.wait()
            obs = observation(load_config(folder))
            section = measure(requests, block, warmup, server.http_port, server.grpc_port,
                              folder.name, obs)  # fmt: skip
    section = replace(
        section,
        wall_s=round(time.perf_counter() - started, 1),
        command=" ".join(["python", "-m", "benchmarks.serving.wire", *sys.argv[1:]]),
    )
    lines = markdown(section)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "wire.json").write_text(json.dumps(section.to_json(), indent=2) + "\n")
    (out / "wire.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
