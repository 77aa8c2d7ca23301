"""The one way the tests run the REAL server: ``python -m geco_server.main`` as a subprocess on
free loopback ports (HTTP + WebSocket, and gRPC), ready once ``GET /readyz`` answers 200,
stopped with SIGTERM (then SIGKILL) at teardown; the process is started, waited on and stopped
by ``geco_server.launcher``, the launcher the benchmarks use too. Every wait here is bounded in
time and waits on something observable (``waiting.wait_for``): readiness, a metric, a log line.

    factory = ServerFactory(repository, tmp_path)
    server = factory("--batching", "none", tls=(cert, key), api_key="k")
    server.client().post("/v1/models/toy/infer", json=...)
    server.policy_stub().Infer(...)
    factory.close()

``tests/integration/support.py``, ``tests/server/grpc_support.py`` and ``tests/deploy/support.py``
build their fixtures and request helpers on this module.

The gRPC stubs are imported only when asked for: our ``inference`` protobuf code must never
share a process with ``tritonclient.grpc`` (both declare ``inference.ServerLiveRequest`` …).
"""

from __future__ import annotations

import difflib
import shutil
import signal
import ssl
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
from prometheus_client.parser import text_string_to_metric_families
from waiting import Unmet, wait_for

from geco_server import launcher
from geco_server.launcher import LaunchError, free_port, free_ports

__all__ = ["free_port", "free_ports"]  # re-exported: the tests' one free-port helper

ROOT = Path(__file__).resolve().parents[1]
READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 15.0
CALL_TIMEOUT_S = 30.0
#: Flags every test server gets unless the test passes its own value for the same flag:
#: text logs (readable in a failure report) and one torch thread (the CI box has two cores
#: shared by the server and the test's client threads).
BASE_FLAGS = {"--log-format": "text", "--threads": "1", "--log-level": "info"}
#: Steps of a "long" request: with tolerance 0 it never converges and uses all of them, which
#: keeps the tiny test model's worker busy for a quarter to half a second (~30-70 µs a step,
#: by machine; more under load). No test relies on that duration: a test that needs the long
#: request to be running waits until the server shows it computing
#: (:meth:`ServerProcess.wait_computing`) and checks afterwards that it was still running when
#: it mattered. A server must be started with ``--max-steps-limit`` at least this to accept it.
LONG_STEPS = 8000


def server_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The caller's environment less any ``GECO_*`` (only the test's flags configure a server),
    with the source tree importable."""
    return launcher.source_env(ROOT, extra)


def merge_flags(flags: Sequence[str], base: Mapping[str, str] = BASE_FLAGS) -> list[str]:
    """``flags`` plus every base flag the caller did not give a value of its own."""
    given = {f for f in flags if f.startswith("--")}
    merged = list(flags)
    for flag, value in base.items():
        if flag not in given:
            merged += [flag, value]
    return merged


class AnsweredFirst(AssertionError):
    """A request meant to be seen computing was answered before ``/metrics`` showed it
    computing: it was too short for this machine (a caller may retry a longer one)."""


@dataclass(frozen=True)
class WorkerProgress:
    """A model's worker as ``/metrics`` shows it: scheduler steps run (``geco_batch_size``'s
    count: one per step, whatever the batching mode) and answers computed (``geco_nfe``'s)."""

    steps: float
    answered: float


@dataclass
class ServerProcess:
    """One running server: its ports, URLs, process, log file, and (when it has them) the
    certificate its clients trust and the API key they send."""

    process: subprocess.Popen[bytes]
    http_port: int
    grpc_port: int
    args: list[str]
    log_path: Path
    tls_cert: Path | None = None
    api_key: str | None = None
    returncode: int | None = None
    channels: list[Any] = field(default_factory=list)

    @property
    def port(self) -> int:
        return self.http_port

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def base_url(self) -> str:
        scheme = "https" if self.tls_cert else "http"
        return f"{scheme}://127.0.0.1:{self.http_port}"

    @property
    def ws_url(self) -> str:
        scheme = "wss" if self.tls_cert else "ws"
        return f"{scheme}://127.0.0.1:{self.http_port}"

    @property
    def http_target(self) -> str:
        return f"127.0.0.1:{self.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def url(self, path: str) -> str:
        return self.base_url + path

    def client(self, **kwargs: Any) -> httpx.Client:
        """An HTTP client on this server (trusting its certificate, if it has one)."""
        kwargs.setdefault("timeout", CALL_TIMEOUT_S)
        kwargs.setdefault("trust_env", False)
        if self.tls_cert:
            kwargs.setdefault("verify", ssl.create_default_context(cafile=str(self.tls_cert)))
        return httpx.Client(base_url=self.base_url, **kwargs)

    http = client

    def channel(self) -> Any:
        """A gRPC channel on this server, closed when the server is stopped."""
        import grpc

        if self.tls_cert:
            credentials = grpc.ssl_channel_credentials(self.tls_cert.read_bytes())
            channel = grpc.secure_channel(self.grpc_target, credentials)
        else:
            channel = grpc.insecure_channel(self.grpc_target)
        self.channels.append(channel)
        return channel

    def policy_stub(self) -> Any:
        from geco_client.proto.geco.v1 import policy_pb2_grpc

        return policy_pb2_grpc.PolicyServiceStub(self.channel())

    def oip_stub(self) -> Any:
        from geco_client.proto.inference import grpc_inference_pb2_grpc

        return grpc_inference_pb2_grpc.GRPCInferenceServiceStub(self.channel())

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> ServerProcess:
        child = launcher.Child(
            self.process, self.args, self.log_path, self.http_port, self.grpc_port,
            cafile=self.tls_cert,
        )  # fmt: skip
        try:
            child.wait_ready(timeout_s)
        except LaunchError as exc:
            raise ServerStartError(self, exc.why) from None
        return self

    def metrics_text(self, client: httpx.Client | None = None) -> str:
        """``/metrics``, read over ``client`` when given (a kept-alive connection answers sooner
        on a busy server than a new one), else over a connection of its own."""
        if client is None:
            with self.client(timeout=10.0) as own:
                return self.metrics_text(own)
        response = client.get("/metrics")
        response.raise_for_status()
        return response.text

    def metric(self, name: str, *, default: float | None = None, **labels: str) -> float:
        """One sample of this server's ``/metrics`` (see :func:`metric_value`)."""
        return metric_value(self.metrics_text(), name, default=default, **labels)

    def progress(self, model: str, client: httpx.Client | None = None) -> WorkerProgress:
        """How far ``model``'s worker has got: scheduler steps run and answers computed
        (read over ``client`` when given, see :meth:`metrics_text`)."""
        text = self.metrics_text(client)
        # Both histograms are exported from the start; before the first request has been
        # computed (resp. stepped) for this model, its series has no sample yet: 0.
        return WorkerProgress(
            steps=metric_value(text, "geco_batch_size_count", model=model, default=0.0),
            answered=metric_value(text, "geco_nfe_count", model=model, default=0.0),
        )

    def wait_computing(
        self, before: WorkerProgress, model: str = "toy", timeout_s: float = 10.0
    ) -> WorkerProgress:
        """Wait until ``model``'s worker has run a step since ``before`` and answered nothing
        since: the (long) request sent after reading ``before`` is being computed, on a server
        that had nothing else to do. Raises :class:`AnsweredFirst` at once if an answer came
        first (the request was too short to be seen computing on this machine)."""
        with self.client(timeout=10.0) as client:

            def computing() -> WorkerProgress | Unmet:
                asked = time.monotonic()
                now = self.progress(model, client)
                if now.answered != before.answered:
                    raise AnsweredFirst(
                        f"{model}: a request was answered before one was seen computing "
                        f"({before} -> {now}; that /metrics read took "
                        f"{time.monotonic() - asked:.2f} s)"
                    )
                return now if now.steps > before.steps else Unmet(f"no step since {before}")

            return wait_for(computing, timeout_s, f"the worker of {model} to compute a request")

    def wait_idle(self, model: str = "toy", timeout_s: float = 10.0) -> WorkerProgress:
        """Wait until nothing waits in ``model``'s queue and its worker runs no step between
        two reads of ``/metrics``: every request sent before is answered."""
        self.wait_queued(0, model, timeout_s)
        last = [self.progress(model)]

        def still() -> bool:
            now = self.progress(model)
            steady, last[0] = now == last[0], now
            return steady

        wait_for(still, timeout_s, f"the worker of {model} to be idle")
        return last[0]

    def wait_queued(self, depth: int, model: str = "toy", timeout_s: float = 10.0) -> None:
        """Wait until exactly ``depth`` requests for ``model`` wait in the queue (its gauge;
        it has no sample before the model's first request: none queued)."""
        wait_for(
            lambda: self.metric("geco_queue_depth", model=model, default=0.0) == depth,
            timeout_s,
            f"geco_queue_depth{{model={model!r}}} == {depth}",
        )

    def wait_log(self, text: str, timeout_s: float = 10.0) -> str:
        """Wait until the server's log holds ``text``; the log up to then."""
        return wait_for(
            lambda: self.log() if text in self.log() else Unmet(self.log()[-500:]),
            timeout_s,
            f"the log line {text!r}",
        )

    def signal(self, signum: int = signal.SIGTERM) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signum)

    def wait(self, timeout_s: float) -> int:
        self.returncode = self.process.wait(timeout=timeout_s)
        return self.returncode

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """SIGTERM, wait up to ``timeout_s``, then SIGKILL; the exit code (negative if killed)."""
        for channel in self.channels:
            channel.close()
        self.channels.clear()
        self.returncode = launcher.stop(self.process, timeout_s)
        return self.returncode


class ServerStartError(RuntimeError):
    def __init__(self, server: ServerProcess, why: str) -> None:
        tail = server.log()[-4000:]
        super().__init__(f"server {' '.join(server.args)} {why}; log tail:\n{tail}")
        self.server = server
        self.address_in_use = "address already in use" in tail.lower()


class ServerFactory:
    """``factory(*flags, env=, repository=, tls=(cert, key), api_key=, wait=True)`` starts a
    server; ``close()`` stops all of them. A start that loses its free port to another process
    is retried on new ports."""

    def __init__(
        self,
        repository: Path,
        workdir: Path,
        base_flags: Mapping[str, str] = BASE_FLAGS,
        ready_timeout_s: float = READY_TIMEOUT_S,
        process_type: type[ServerProcess] = ServerProcess,
    ) -> None:
        self.repository = repository
        self.workdir = workdir
        self.base_flags = dict(base_flags)
        self.ready_timeout_s = ready_timeout_s
        self.process_type = process_type
        self.servers: list[ServerProcess] = []

    def __call__(
        self,
        *flags: str,
        env: Mapping[str, str] | None = None,
        repository: Path | None = None,
        tls: tuple[Path, Path] | None = None,
        api_key: str | None = None,
        wait: bool = True,
    ) -> ServerProcess:
        for attempt in range(3):
            server = self._spawn(list(flags), env, repository or self.repository, tls, api_key)
            if not wait:
                return server
            try:
                return server.wait_ready(self.ready_timeout_s)
            except ServerStartError as exc:
                server.stop(timeout_s=5)
                if not exc.address_in_use or attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def _spawn(
        self,
        flags: list[str],
        env: Mapping[str, str] | None,
        repository: Path,
        tls: tuple[Path, Path] | None,
        api_key: str | None,
    ) -> ServerProcess:
        http_port, grpc_port = free_ports(2)
        extra: list[str] = []
        if tls:
            extra += ["--tls-cert-file", str(tls[0]), "--tls-key-file", str(tls[1])]
        if api_key:
            key_file = self.workdir / f"keys-{len(self.servers)}.txt"
            key_file.write_text(f"# test keys\n{api_key}\n")
            extra += ["--api-key-file", str(key_file)]
        args = launcher.server_command(
            repository, http_port, grpc_port, merge_flags(flags + extra, self.base_flags)
        )
        log_path = self.workdir / f"server-{len(self.servers)}-{http_port}.log"
        child = launcher.launch(
            args, log_path, http_port=http_port, grpc_port=grpc_port, env=server_env(env), cwd=ROOT
        )
        server = self.process_type(
            child.process, http_port, grpc_port, args, log_path, tls[0] if tls else None, api_key
        )
        self.servers.append(server)
        return server

    def close(self) -> None:
        for server in self.servers:
            server.stop()


def make_repository(root: Path, checkpoint: Path, name: str) -> Path:
    """A model repository ``root/repo`` holding ``checkpoint`` as model ``name`` (without its
    ``train_state/``)."""
    repo = root / "repo"
    shutil.copytree(checkpoint, repo / name, ignore=shutil.ignore_patterns("train_state"))
    return repo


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


#: The sample names a metric family of each type exposes.
_SUFFIXES = {
    "counter": ("_total", "_created"),
    "gauge": ("",),
    "histogram": ("_bucket", "_count", "_sum", "_created"),
    "summary": ("", "_count", "_sum", "_created"),
    "info": ("_info",),
}


def metric_value(text: str, name: str, *, default: float | None = None, **labels: str) -> float:
    """The value of the one sample ``name`` whose labels include ``labels`` on the Prometheus
    exposition ``text``.

    A sample that is not there raises ``AssertionError`` naming the metric and the labels, so
    a typo cannot read as 0. ``default`` is for the one legitimate absence: the family is
    exported (its ``# TYPE`` line is on the page) but this labelled series has no sample yet,
    e.g. a counter nothing has incremented. An unknown metric name raises even then, and so
    does a ``labels`` that matches several samples.
    """
    families = list(text_string_to_metric_families(text))
    found = [
        sample
        for family in families
        for sample in family.samples
        if sample.name == name and labels.items() <= sample.labels.items()
    ]
    if len(found) == 1:
        return float(found[0].value)
    if found:
        raise AssertionError(f"{name}{labels} matches {len(found)} samples: {found}")
    exported = {
        family.name + suffix for family in families for suffix in _SUFFIXES.get(family.type, ("",))
    }
    if default is not None and name in exported:
        return default
    series = [
        sample.labels for family in families for sample in family.samples if sample.name == name
    ]
    if name not in exported:
        close = difflib.get_close_matches(name, sorted(exported), n=3)
        raise AssertionError(f"no metric {name} on the page (close names: {close})")
    raise AssertionError(f"no sample {name}{labels} on the page; its series: {series}")
