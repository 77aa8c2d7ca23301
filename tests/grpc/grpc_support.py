"""What the gRPC tests share: the real server as a subprocess on free loopback ports (HTTP and
gRPC), channels and stubs, request builders.

The subprocess idea is that of ``tests/integration``: ``python -m geco_server.main`` with a
model repository made in tmp, ready once ``GET /readyz`` answers 200, stopped with SIGTERM
(then SIGKILL) at teardown; every wait is bounded.

This module imports our ``inference`` protobuf code, so it must never share a process with
``tritonclient.grpc`` (both declare ``inference.ServerLiveRequest`` …): the tritonclient.grpc
checks run in a subprocess, ``triton_grpc_peer.py``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np

from geco.toy import PROMPT_KEY, STATE_KEY, label_state
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.geco.v1 import policy_pb2_grpc as pb_grpc
from geco_client.proto.inference import grpc_inference_pb2 as oip_pb
from geco_client.proto.inference import grpc_inference_pb2_grpc as oip_grpc

ROOT = Path(__file__).resolve().parents[2]
MODEL = "toy"
NUM_LABELS = 3
HORIZON, ACTION_DIM = 4, 2
READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 15.0
CALL_TIMEOUT_S = 15.0
BASE_FLAGS = {"--log-format": "text", "--threads": "1", "--log-level": "info"}
#: With ``--max-steps-limit LONG_STEPS`` a request of ``LONG_STEPS`` steps at tolerance 0 keeps
#: the tiny model's worker busy for about half a second.
LONG_STEPS = 4000
API_KEY = "test-key-0123456789"


def free_ports(count: int) -> list[int]:
    """``count`` distinct free loopback ports (all held open until all are chosen)."""
    with contextlib.ExitStack() as stack:
        ports = []
        for _ in range(count):
            sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
            sock.bind(("127.0.0.1", 0))
            ports.append(sock.getsockname()[1])
        return ports


def server_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GECO_")}
    paths = [str(ROOT), str(ROOT / "server"), str(ROOT / "client")]
    if env.get("PYTHONPATH"):
        paths.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(paths)
    env["PYTHONUNBUFFERED"] = "1"
    return env


@dataclass
class ServerProcess:
    process: subprocess.Popen[bytes]
    http_port: int
    grpc_port: int
    args: list[str]
    log_path: Path
    tls_cert: Path | None = None
    api_key: str | None = None
    channels: list[grpc.Channel] = field(default_factory=list)

    @property
    def base_url(self) -> str:
        scheme = "https" if self.tls_cert else "http"
        return f"{scheme}://127.0.0.1:{self.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def http_target(self) -> str:
        return f"127.0.0.1:{self.http_port}"

    def url(self, path: str) -> str:
        return self.base_url + path

    def http(self, **kwargs: Any) -> httpx.Client:
        kwargs.setdefault("timeout", CALL_TIMEOUT_S)
        if self.tls_cert:
            kwargs.setdefault("verify", ssl.create_default_context(cafile=str(self.tls_cert)))
        return httpx.Client(base_url=self.base_url, **kwargs)

    def channel(self) -> grpc.Channel:
        if self.tls_cert:
            credentials = grpc.ssl_channel_credentials(self.tls_cert.read_bytes())
            channel = grpc.secure_channel(self.grpc_target, credentials)
        else:
            channel = grpc.insecure_channel(self.grpc_target)
        self.channels.append(channel)
        return channel

    def policy_stub(self) -> pb_grpc.PolicyServiceStub:
        return pb_grpc.PolicyServiceStub(self.channel())

    def oip_stub(self) -> oip_grpc.GRPCInferenceServiceStub:
        return oip_grpc.GRPCInferenceServiceStub(self.channel())

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> ServerProcess:
        deadline = time.monotonic() + timeout_s
        last = "no answer yet"
        with self.http(timeout=2.0) as client:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    raise ServerStartError(self, f"exited with {self.process.returncode}")
                try:
                    response = client.get("/readyz")
                    if response.status_code == 200:
                        return self
                    last = f"/readyz {response.status_code}"
                except httpx.HTTPError as exc:
                    last = repr(exc)
                time.sleep(0.05)
        raise ServerStartError(self, f"not ready after {timeout_s:.0f} s ({last})")

    def metrics_text(self) -> str:
        with self.http() as client:
            response = client.get("/metrics")
        response.raise_for_status()
        return response.text

    def signal(self, signum: int = signal.SIGTERM) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signum)

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        for channel in self.channels:
            channel.close()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=10)
        return self.process.returncode


class ServerStartError(RuntimeError):
    def __init__(self, server: ServerProcess, why: str) -> None:
        tail = server.log()[-4000:]
        super().__init__(f"server {' '.join(server.args)} {why}; log tail:\n{tail}")
        self.port_taken = "address already in use" in tail.lower() or "bind" in tail.lower()


class ServerFactory:
    """``factory(*flags, tls=(cert, key), api_key=...)`` starts a server; all stop at close."""

    def __init__(self, repository: Path, workdir: Path) -> None:
        self.repository = repository
        self.workdir = workdir
        self.servers: list[ServerProcess] = []

    def __call__(
        self,
        *flags: str,
        tls: tuple[Path, Path] | None = None,
        api_key: str | None = None,
        wait: bool = True,
    ) -> ServerProcess:
        for attempt in range(3):  # a free port can be taken before the server binds it
            server = self._spawn(list(flags), tls, api_key)
            if not wait:
                return server
            try:
                return server.wait_ready()
            except ServerStartError as exc:
                server.stop(timeout_s=5)
                if not exc.port_taken or attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def _spawn(
        self, flags: list[str], tls: tuple[Path, Path] | None, api_key: str | None
    ) -> ServerProcess:
        http_port, grpc_port = free_ports(2)
        given = {f for f in flags if f.startswith("--")}
        extra = [
            x for flag, value in BASE_FLAGS.items() if flag not in given for x in (flag, value)
        ]
        if tls:
            extra += ["--tls-cert-file", str(tls[0]), "--tls-key-file", str(tls[1])]
        if api_key:
            key_file = self.workdir / f"keys-{len(self.servers)}.txt"
            key_file.write_text(f"# test keys\n{api_key}\n")
            extra += ["--api-key-file", str(key_file)]
        args = [
            sys.executable, "-m", "geco_server.main",
            "--model-repository", str(self.repository),
            "--host", "127.0.0.1",
            "--http-port", str(http_port),
            "--grpc-port", str(grpc_port),
            *flags, *extra,
        ]  # fmt: skip
        log_path = self.workdir / f"server-{len(self.servers)}-{http_port}.log"
        with open(log_path, "wb") as log:
            process = subprocess.Popen(
                args,
                cwd=ROOT,
                env=server_env(),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        server = ServerProcess(
            process, http_port, grpc_port, args, log_path, tls[0] if tls else None, api_key
        )
        self.servers.append(server)
        return server

    def close(self) -> None:
        for server in self.servers:
            server.stop()


def make_certificate(folder: Path) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and localhost (the openssl command line)."""
    cert, key = folder / "cert.pem", folder / "key.pem"
    command = [
        "openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
        "-keyout", str(key), "-out", str(cert), "-subj", "/CN=localhost",
        "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
    ]  # fmt: skip
    subprocess.run(command, check=True, capture_output=True, timeout=60)
    return cert, key


# --- requests -----------------------------------------------------------------------------


def state(label: int = 0) -> np.ndarray:
    return label_state(label % NUM_LABELS, NUM_LABELS).astype(np.float32)


def prompt(label: int = 0) -> str:
    return f"go to target {label % NUM_LABELS}"


def tensor(array: np.ndarray) -> pb.Tensor:
    array = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return pb.Tensor(dtype=array.dtype.name, shape=list(array.shape), data=array.tobytes())


def infer_request(label: int = 0, *, request_id: str = "", **params: Any) -> pb.InferRequest:
    return pb.InferRequest(
        id=request_id,
        model=MODEL,
        observation={STATE_KEY: tensor(state(label))},
        prompt=prompt(label),
        parameters=pb.InferParameters(**params),
    )


def actions_of(response: pb.InferResponse) -> np.ndarray:
    t = response.actions
    return np.frombuffer(t.data, dtype=np.dtype(t.dtype).newbyteorder("<")).reshape(t.shape)


def native_http_infer(server: ServerProcess, label: int, **params: Any) -> dict[str, Any]:
    """The native HTTP API's answer (``POST /v1/models/toy/infer``, JSON)."""
    body = {STATE_KEY: state(label).tolist(), PROMPT_KEY: prompt(label), **params}
    headers = {"Authorization": f"Api-Key {server.api_key}"} if server.api_key else {}
    with server.http() as client:
        response = client.post(f"/v1/models/{MODEL}/infer", json=body, headers=headers)
    response.raise_for_status()
    return response.json()


def oip_param(value: Any) -> oip_pb.InferParameter:
    if isinstance(value, bool):
        return oip_pb.InferParameter(bool_param=value)
    if isinstance(value, int):
        return oip_pb.InferParameter(int64_param=value)
    if isinstance(value, float):
        return oip_pb.InferParameter(double_param=value)
    return oip_pb.InferParameter(string_param=value)


def oip_request(
    label: int = 0,
    *,
    inputs: Sequence[tuple[str, str, Sequence[int], bytes]] | None = None,
    **params: Any,
) -> oip_pb.ModelInferRequest:
    """A ModelInferRequest with raw inputs: the good observation of ``label`` by default."""
    if inputs is None:
        text = prompt(label).encode()
        inputs = [
            (STATE_KEY, "FP32", [1, 2], state(label).astype("<f4").tobytes()),
            (PROMPT_KEY, "BYTES", [1], len(text).to_bytes(4, "little") + text),
        ]
    request = oip_pb.ModelInferRequest(model_name=MODEL, id=f"req-{label}")
    for name, datatype, shape, data in inputs:
        request.inputs.add(name=name, datatype=datatype, shape=list(shape))
        request.raw_input_contents.append(data)
    for key, value in params.items():
        request.parameters[key].CopyFrom(oip_param(value))
    return request


def oip_outputs(response: oip_pb.ModelInferResponse) -> dict[str, np.ndarray]:
    dtypes = {"FP32": "<f4", "INT32": "<i4", "BOOL": np.bool_}
    return {
        out.name: np.frombuffer(raw, dtype=dtypes[out.datatype]).reshape(out.shape)
        for out, raw in zip(response.outputs, response.raw_output_contents, strict=True)
    }


def code_of(call: Any) -> grpc.StatusCode:
    """The status code of a call that must fail (``call`` raises ``grpc.RpcError``)."""
    try:
        call()
    except grpc.RpcError as exc:
        return exc.code()
    raise AssertionError("the call succeeded")


def metric_value(text: str, name: str, **labels: str) -> float:
    """The value of one sample of the Prometheus exposition ``text`` (0 when absent)."""
    for line in text.splitlines():
        if not line.startswith(name + "{") and line.split(" ")[0] != name:
            continue
        head, _, value = line.rpartition(" ")
        if all(f'{k}="{v}"' in head for k, v in labels.items()):
            return float(value)
    return 0.0
