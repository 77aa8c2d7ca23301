"""A rolling restart behind a real load balancer, counted request by request.

Three replicas of the server (containers of the image, or ``python -m geco_server.main``
processes where no container engine runs) behind Debian's HAProxy, which forwards HTTP and
WebSocket on one port and gRPC (h2c) on another and health-checks every replica's
``GET /readyz``. Robot clients run closed loops over every transport: geco_client on
``ws://``, ``http://`` and ``grpc://``, and the stock openpi ``WebsocketClientPolicy``. Then
each replica in turn gets SIGTERM (it goes unready, drains and exits), is started again, and
the next one goes only once this one is ready again and HAProxy has it back, as a Kubernetes
rolling update takes pods one at a time.

Everything listens on and talks to 127.0.0.1 only. Every loop is bounded in time and count.
Used by ``run.py`` (the benchmark) and ``tests/deploy/test_rolling.py`` (its short version).
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import httpx
import numpy as np

from geco_server.launcher import free_ports

ROOT = Path(__file__).resolve().parents[2]

MODEL = "toy-multimodal"
STATE_KEY, PROMPT_KEY = "observation/state", "prompt"
TRANSPORTS = ("ws", "http", "grpc", "openpi")
#: The image's drain (GECO_SHUTDOWN_GRACE_S, 30 s) plus a margin, as `docker stop -t 40`.
STOP_GRACE_S = 40
READY_TIMEOUT_S = 120.0
#: HAProxy's health checks: every 250 ms, each answered within 1 s; two failures in a row mark a
#: replica down (one slow answer from a busy but healthy replica does not: with one failure,
#: all three were once down at once on a loaded machine and HAProxy answered 503 itself), one
#: success up.
CHECK_INTER_MS = 250


def wait_until(
    condition: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.05
) -> Any:
    """Poll ``condition`` until truthy (exceptions count as not yet); bounded."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while True:
        try:
            last = condition()
        except Exception as exc:
            last = exc
        else:
            if last:
                return last
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not within {timeout_s:g} s (last: {last!r})")
        time.sleep(poll_s)  # the poll interval of a bounded wait


def observation(i: int) -> dict[str, Any]:
    angle = 2 * np.pi * (i % 3) / 3
    state = np.array([np.cos(angle), np.sin(angle)], dtype=np.float32)
    return {STATE_KEY: state, PROMPT_KEY: f"go to target {i % 3}"}


# --- replicas ------------------------------------------------------------------------------


@dataclass
class Replica:
    """One server replica on fixed loopback ports (HAProxy names them)."""

    index: int
    http_port: int
    grpc_port: int
    log_dir: Path

    @property
    def name(self) -> str:
        return f"r{self.index}"

    def start(self) -> None:
        raise NotImplementedError

    def stop(self, grace_s: int = STOP_GRACE_S) -> int:
        """SIGTERM, wait for the exit (SIGKILL after ``grace_s``): the exit code."""
        raise NotImplementedError

    def remove(self) -> None:
        raise NotImplementedError

    def log(self) -> str:
        raise NotImplementedError

    def ready(self) -> bool:
        response = httpx.get(
            f"http://127.0.0.1:{self.http_port}/readyz", timeout=2.0, trust_env=False
        )
        return response.status_code == 200

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        wait_until(self.ready, timeout_s, f"replica {self.name} ready")


@dataclass
class ProcessReplica(Replica):
    """``python -m geco_server.main`` from this checkout."""

    flags: Sequence[str] = ()
    process: subprocess.Popen[bytes] | None = None
    starts: int = 0

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("GECO_")}
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "server"), str(ROOT / "client")])
        self.starts += 1
        log = open(self.log_dir / f"{self.name}-{self.starts}.log", "wb")  # noqa: SIM115
        self.process = subprocess.Popen(
            [
                sys.executable, "-m", "geco_server.main",
                "--model-repository", str(ROOT / "models"),
                "--host", "127.0.0.1",
                "--http-port", str(self.http_port),
                "--grpc-port", str(self.grpc_port),
                "--threads", "1",
                "--log-format", "text",
                *self.flags,
            ],
            env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
        )  # fmt: skip
        log.close()

    def stop(self, grace_s: int = STOP_GRACE_S) -> int:
        assert self.process is not None
        self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait(timeout=10)

    def remove(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait(timeout=10)

    def log(self) -> str:
        return (self.log_dir / f"{self.name}-{self.starts}.log").read_text(errors="replace")


class Engine(Protocol):
    """What a replica needs of a container engine (``deploy/image/engine.py``'s ``Engine``)."""

    run_flags: list[str]

    @property
    def is_podman(self) -> bool: ...

    def run(
        self, *args: str, timeout: float = 120.0, check: bool = True, input: str | None = None
    ) -> subprocess.CompletedProcess[str]: ...


@dataclass
class ContainerReplica(Replica):
    """A container of the image (read-only root, tmpfs /tmp), restarted in place."""

    engine: Engine | None = None
    image: str = "geco-serve:latest"
    flags: Sequence[str] = ()
    created: bool = False

    @property
    def container(self) -> str:
        return f"geco-rolling-{os.getpid()}-{self.name}"

    def start(self) -> None:
        assert self.engine is not None
        if self.created:
            self.engine.run("start", self.container, timeout=120)
            return
        self.engine.run(
            "run", "-d", "--name", self.container, *self.engine.run_flags,
            "--read-only", "--tmpfs", "/tmp:rw,size=64m,mode=1777",
            "-p", f"127.0.0.1:{self.http_port}:8000", "-p", f"127.0.0.1:{self.grpc_port}:8001",
            "-e", "GECO_THREADS=1", "-e", "GECO_LOG_FORMAT=text",
            self.image, *self.flags,
            timeout=120,
        )  # fmt: skip
        self.created = True

    def stop(self, grace_s: int = STOP_GRACE_S) -> int:
        assert self.engine is not None
        self.engine.run("stop", "-t", str(grace_s), self.container, timeout=grace_s + 60)
        out = self.engine.run("inspect", "--format", "{{.State.ExitCode}}", self.container)
        return int(out.stdout.strip())

    def remove(self) -> None:
        if self.engine is not None and self.created:
            now = ("-t", "0") if self.engine.is_podman else ()
            self.engine.run("rm", "-f", *now, self.container, check=False, timeout=120)

    def log(self) -> str:
        assert self.engine is not None
        done = self.engine.run("logs", self.container, check=False, timeout=60)
        return done.stdout + done.stderr


# --- the load balancer ---------------------------------------------------------------------

HAPROXY_CONFIG = """\
# Written by benchmarks/rolling/rolling.py: HTTP + WebSocket on {http_port}, gRPC (h2c) on
# {grpc_port}, each replica health-checked on GET /readyz (its HTTP port, for both).
global
    log stdout format raw local0 info
    stats socket {socket} mode 600 level admin
    maxconn 2000

defaults
    log global
    mode http
    option httplog
    timeout connect 1s
    timeout client 60s
    timeout server 60s
    timeout tunnel 1h
    timeout http-keep-alive 30s
    # A request that found a replica gone (refused, reset, no answer) or draining (503) is
    # sent again to another one; inference is stateless, so a retry is safe. Only a request
    # HAProxy holds whole can be sent again: wait for the body before forwarding.
    option http-buffer-request
    retries 3
    option redispatch 1
    retry-on conn-failure empty-response response-timeout 503
    timeout check 1s
    default-server inter {inter}ms fastinter {inter}ms downinter {inter}ms fall 2 rise 1

frontend fe_http
    bind 127.0.0.1:{http_port}
    default_backend be_http

frontend fe_grpc
    bind 127.0.0.1:{grpc_port} proto h2
    default_backend be_grpc

backend be_http
    # WebSockets stay on one replica for their life: spread them by open connections.
    balance leastconn
    option httpchk GET /readyz
    http-check expect status 200
{http_servers}

backend be_grpc
    balance roundrobin
    option httpchk GET /readyz
    http-check expect status 200
{grpc_servers}
"""


@dataclass
class LoadBalancer:
    process: subprocess.Popen[bytes]
    http_port: int
    grpc_port: int
    socket_path: Path
    log_path: Path
    config_path: Path

    def command(self, line: str) -> str:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.settimeout(5.0)
            sock.connect(str(self.socket_path))
            sock.sendall(line.encode() + b"\n")
            chunks = []
            while chunk := sock.recv(65536):
                chunks.append(chunk)
        return b"".join(chunks).decode()

    def stats(self) -> list[dict[str, str]]:
        text = self.command("show stat").lstrip("# ")
        return list(csv.DictReader(io.StringIO(text)))

    def server_status(self) -> dict[tuple[str, str], str]:
        return {
            (row["pxname"], row["svname"]): row["status"]
            for row in self.stats()
            if row["svname"] not in ("FRONTEND", "BACKEND")
        }

    def is_up(self, replica: str) -> bool:
        status = self.server_status()
        return all(status.get((be, replica), "").startswith("UP") for be in ("be_http", "be_grpc"))

    def totals(self) -> dict[str, int]:
        """5xx answered to clients, retries and redispatches, over both frontends/backends."""
        out = {"frontend_5xx": 0, "backend_5xx": 0, "retries": 0, "redispatches": 0,
               "server_5xx": 0, "check_downs": 0}  # fmt: skip
        for row in self.stats():

            def value(key: str, row: dict[str, str] = row) -> int:
                return int(row.get(key) or 0)

            if row["svname"] == "FRONTEND":
                out["frontend_5xx"] += value("hrsp_5xx")
            elif row["svname"] == "BACKEND":
                out["backend_5xx"] += value("hrsp_5xx")
                out["retries"] += value("wretr")
                out["redispatches"] += value("wredis")
            else:
                out["server_5xx"] += value("hrsp_5xx")
                out["check_downs"] += value("chkdown")
        return out

    def set_state(self, replica: str, state: str) -> None:
        """``drain`` (no new requests or connections; open ones go on), ``ready``."""
        for backend in ("be_http", "be_grpc"):
            answer = self.command(f"set server {backend}/{replica} state {state}")
            if answer.strip():
                raise RuntimeError(f"haproxy: set server {backend}/{replica}: {answer}")

    def is_drained(self, replica: str) -> bool:
        status = self.server_status()
        return all("DRAIN" in status.get((be, replica), "") for be in ("be_http", "be_grpc"))

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=10)


def haproxy_binary() -> str | None:
    return shutil.which("haproxy") or (
        "/usr/sbin/haproxy" if Path("/usr/sbin/haproxy").exists() else None
    )


def start_load_balancer(replicas: Sequence[Replica], workdir: Path) -> LoadBalancer:
    binary = haproxy_binary()
    if binary is None:
        raise RuntimeError("no haproxy (Debian: apt-get install haproxy)")
    http_port, grpc_port = free_ports(2)
    socket_path = workdir / "haproxy.sock"
    config = HAPROXY_CONFIG.format(
        http_port=http_port,
        grpc_port=grpc_port,
        socket=socket_path,
        inter=CHECK_INTER_MS,
        http_servers="\n".join(
            f"    server {r.name} 127.0.0.1:{r.http_port} check" for r in replicas
        ),
        grpc_servers="\n".join(
            f"    server {r.name} 127.0.0.1:{r.grpc_port} proto h2 check "
            f"port {r.http_port} check-proto h1"
            for r in replicas
        ),
    )
    config_path = workdir / "haproxy.cfg"
    config_path.write_text(config)
    check = subprocess.run([binary, "-c", "-f", str(config_path)], capture_output=True, text=True)
    if check.returncode != 0:
        raise RuntimeError(f"haproxy -c: {check.stdout}{check.stderr}")
    log_path = workdir / "haproxy.log"
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [binary, "-db", "-f", str(config_path)],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    lb = LoadBalancer(process, http_port, grpc_port, socket_path, log_path, config_path)
    wait_until(lambda: socket_path.exists() and lb.stats(), 20, "haproxy's stats socket")
    return lb


# --- robot clients -------------------------------------------------------------------------


@dataclass
class Sample:
    started: float  # time.monotonic()
    latency_s: float


@dataclass
class ClientStats:
    transport: str
    sent: int = 0
    answered: int = 0
    errors: list[str] = field(default_factory=list)
    reconnects: int = 0
    samples: list[Sample] = field(default_factory=list)


class Robot(threading.Thread):
    """One robot: a closed loop of calls (observation, answer, next) until told to stop."""

    def __init__(
        self,
        transport: str,
        index: int,
        lb: LoadBalancer,
        stop: threading.Event,
        period_s: float,
        deadline: float,
        timeout_s: float = 30.0,
    ) -> None:
        super().__init__(name=f"robot-{transport}-{index}", daemon=True)
        self.stats = ClientStats(transport)
        self.index = index
        self.lb = lb
        self.stop_event = stop
        self.period_s = period_s
        self.deadline = deadline
        self.timeout_s = timeout_s
        self.fatal: BaseException | None = None

    # geco_client: one RemotePolicy, whose reconnects are counted at its transport's open()
    def _geco_policy(self) -> Any:
        import geco_client

        url = {
            "ws": f"ws://127.0.0.1:{self.lb.http_port}",
            "http": f"http://127.0.0.1:{self.lb.http_port}",
            "grpc": f"grpc://127.0.0.1:{self.lb.grpc_port}",
        }[self.stats.transport]
        policy = geco_client.connect(url, model=MODEL, timeout=self.timeout_s, connect_timeout=30)
        transport = policy.transport
        original = transport.open

        def counted_open(timeout_s: float) -> Any:
            self.stats.reconnects += 1
            return original(timeout_s)

        transport.open = counted_open  # type: ignore[method-assign]
        return policy

    def _openpi_connect(self) -> Any:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        return wait_until(
            lambda: WebsocketClientPolicy(f"ws://127.0.0.1:{self.lb.http_port}/ws/{MODEL}"),
            30,
            "the stock openpi client to connect",
        )

    def run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:
            self.fatal = exc

    def _loop(self) -> None:
        openpi = self.stats.transport == "openpi"
        client = self._openpi_connect() if openpi else self._geco_policy()
        i = self.index
        next_at = time.monotonic()
        while not self.stop_event.is_set() and time.monotonic() < self.deadline:
            obs = observation(i)
            i += 1
            started = time.monotonic()
            self.stats.sent += 1
            try:
                if openpi:
                    reply, client = self._openpi_call(client, obs)
                else:
                    reply = client.infer(obs)
            except Exception as exc:
                self.stats.errors.append(f"{type(exc).__name__}: {exc}"[:300])
            else:
                if np.asarray(reply["actions"]).ndim == 2:
                    self.stats.answered += 1
                    self.stats.samples.append(Sample(started, time.monotonic() - started))
                else:
                    self.stats.errors.append(f"bad reply: {list(reply)}")
            if self.period_s > 0:
                next_at = max(next_at + self.period_s, time.monotonic())
                self.stop_event.wait(max(0.0, next_at - time.monotonic()))  # the robot's tick
        if openpi:
            client._ws.close()
        else:
            client.close()

    def _openpi_call(self, client: Any, obs: dict[str, Any]) -> tuple[Any, Any]:
        """The stock client has no reconnect: a robot on it reconnects when its connection
        was closed (a drained replica closes with 1012) and sends the observation again, as
        geco_client does by itself. A text frame (the server's error) stays an error."""
        from websockets.exceptions import ConnectionClosed

        try:
            return client.infer(obs), client
        except (ConnectionClosed, OSError):
            with contextlib.suppress(Exception):
                client._ws.close()
            client = self._openpi_connect()
            self.stats.reconnects += 1
            return client.infer(obs), client


# --- the roll ------------------------------------------------------------------------------


@dataclass
class Step:
    replica: str
    sigterm_at: float
    exit_code: int
    stopped_s: float  # SIGTERM → exit
    lb_down_s: float | None  # SIGTERM → HAProxy marks it down (both backends)
    ready_s: float  # start → /readyz 200
    back_s: float  # start → HAProxy has it up again


@dataclass(frozen=True)
class Window:
    """Latencies (ms) of the calls started in a time window; NaN quantiles when ``n`` is 0."""

    n: int
    p50_ms: float
    p99_ms: float


@dataclass(frozen=True)
class TransportSummary:
    """One transport's robots over the whole run: calls sent, answered, lost, errors and
    reconnects; latency while steady and during the roll; up to 5 distinct errors."""

    clients: int
    sent: int
    answered: int
    lost: int
    errors: int
    reconnects: int
    steady: Window
    during_roll: Window
    error_examples: list[str]


@dataclass
class RollResult:
    mode: str
    replicas: int
    clients: dict[str, int]
    steady_before: tuple[float, float]
    roll: tuple[float, float]
    steady_after: tuple[float, float]
    out_of_rotation_first: bool
    steps: list[Step]
    stats: list[ClientStats]
    lb: dict[str, int]
    fatal: list[str]

    def by_transport(self) -> dict[str, TransportSummary]:
        out: dict[str, TransportSummary] = {}
        for transport in TRANSPORTS:
            group = [s for s in self.stats if s.transport == transport]
            if not group:
                continue
            sent = sum(s.sent for s in group)
            answered = sum(s.answered for s in group)
            errors = sum(len(s.errors) for s in group)
            samples = [x for s in group for x in s.samples]
            out[transport] = TransportSummary(
                clients=len(group),
                sent=sent,
                answered=answered,
                lost=sent - answered,
                errors=errors,
                reconnects=sum(s.reconnects for s in group),
                steady=percentiles(samples, [self.steady_before, self.steady_after]),
                during_roll=percentiles(samples, [self.roll]),
                error_examples=sorted({e for s in group for e in s.errors})[:5],
            )
        return out


def percentiles(samples: list[Sample], windows: list[tuple[float, float]]) -> Window:
    values = [s.latency_s for s in samples if any(a <= s.started < b for a, b in windows)]
    if not values:
        return Window(n=0, p50_ms=float("nan"), p99_ms=float("nan"))
    array = np.asarray(values) * 1e3
    return Window(
        n=len(values),
        p50_ms=float(np.percentile(array, 50)),
        p99_ms=float(np.percentile(array, 99)),
    )


def make_replicas(
    mode: str, count: int, workdir: Path, engine: Engine | None, image: str, flags: Sequence[str]
) -> list[Replica]:
    replicas: list[Replica] = []
    for index in range(count):
        http_port, grpc_port = free_ports(2)
        if mode == "container":
            replicas.append(
                ContainerReplica(index, http_port, grpc_port, workdir, engine, image, flags)
            )
        else:
            replicas.append(ProcessReplica(index, http_port, grpc_port, workdir, flags))
    return replicas


def roll(
    replicas: Sequence[Replica],
    lb: LoadBalancer,
    clients: dict[str, int],
    steady_s: float | None,
    period_s: float,
    mode: str,
    log: Callable[[str], None] = print,
    max_s: float = 900.0,
    out_of_rotation_first: bool = True,
    steady_answers: int = 20,
) -> RollResult:
    """Steady load, the roll (one replica at a time), steady load again; then the counts.

    ``out_of_rotation_first``: as Kubernetes does, the replica leaves the load balancer before
    it gets SIGTERM (a terminating pod leaves the Service's endpoints while its preStop hook
    runs): here HAProxy's ``drain`` state, which stops new requests and connections at once
    and lets open ones go on. It rejoins (``ready``) once restarted and ready. Without it, the
    replica is taken out only by its health check failing once SIGTERM has made it unready.

    The steady windows last ``steady_s`` seconds, or (``steady_s=None``) until every robot has
    had ``steady_answers`` more answers.
    """
    stop = threading.Event()
    deadline = time.monotonic() + max_s
    robots = [
        Robot(transport, i, lb, stop, period_s, deadline)
        for transport, n in clients.items()
        for i in range(n)
    ]
    for robot in robots:
        robot.start()
    try:
        wait_until(
            lambda: all(r.stats.answered > 0 or r.fatal for r in robots), 60, "every robot answered"
        )

        def steady() -> None:
            """The load runs on its own; this only marks how long the window lasts."""
            if steady_s is not None:
                stop.wait(steady_s)
                return
            base = [r.stats.answered for r in robots]
            wait_until(
                lambda: all(r.stats.answered >= b + steady_answers or r.fatal
                            for r, b in zip(robots, base, strict=True)),
                120,
                f"{steady_answers} more answers for every robot",
            )  # fmt: skip

        t0 = time.monotonic()
        steady()
        steady_before = (t0, time.monotonic())
        roll_start = time.monotonic()
        steps = []
        for replica in replicas:
            if out_of_rotation_first:
                lb.set_state(replica.name, "drain")
                wait_until(lambda r=replica: lb.is_drained(r.name), 10, f"{replica.name} drained")
            log(f"rolling {replica.name}: SIGTERM")
            sigterm = time.monotonic()
            down_at: list[float] = []
            watcher = threading.Thread(
                target=_watch_down, args=(lb, replica.name, down_at, sigterm + 60), daemon=True
            )
            watcher.start()
            code = replica.stop()
            stopped = time.monotonic() - sigterm
            watcher.join(timeout=60)
            started = time.monotonic()
            replica.start()
            replica.wait_ready()
            ready = time.monotonic() - started
            if out_of_rotation_first:
                lb.set_state(replica.name, "ready")
            wait_until(lambda r=replica: lb.is_up(r.name), 60, f"haproxy has {replica.name} up")
            back = time.monotonic() - started
            steps.append(
                Step(replica.name, sigterm - roll_start, code, stopped,
                     down_at[0] - sigterm if down_at else None, ready, back)
            )  # fmt: skip
            log(
                f"rolling {replica.name}: exit {code} after {stopped:.2f} s, ready in {ready:.2f} s"
            )
        roll_end = time.monotonic()
        t1 = time.monotonic()
        steady()
        steady_after = (t1, time.monotonic())
    finally:
        stop.set()
        for robot in robots:
            robot.join(timeout=60)
    return RollResult(
        mode=mode,
        replicas=len(replicas),
        clients=dict(clients),
        steady_before=steady_before,
        roll=(roll_start, roll_end),
        steady_after=steady_after,
        out_of_rotation_first=out_of_rotation_first,
        steps=steps,
        stats=[r.stats for r in robots],
        lb=lb.totals(),
        fatal=[f"{r.name}: {r.fatal!r}" for r in robots if r.fatal],
    )


def _watch_down(lb: LoadBalancer, name: str, out: list[float], until: float) -> None:
    while time.monotonic() < until:
        try:
            status = lb.server_status()
        except OSError:
            status = {}
        if all(not status.get((be, name), "UP").startswith("UP") for be in ("be_http", "be_grpc")):
            out.append(time.monotonic())
            return
        time.sleep(0.02)  # the watcher's poll interval (bounded by `until`)
