"""``geco-score`` scaled out: one replica vs two behind HAProxy, and a restart mid-job.

    python -m benchmarks.serving.score_scaleout [--items 6000] [--concurrency 4] [--quick]

Two server replicas (``geco_server.launcher``, one torch thread each, the bundled MT10 model
unless ``--model``) and Debian's HAProxy in front of them (health checks on ``/readyz``,
``leastconn``, a refused or failed request sent again to the other replica, as
``benchmarks/rolling`` runs it). The same recorded JSON-lines file is scored by ``geco-score``
(a subprocess, the shipped command) in turns, each variant once a round:

- ``one-c1``: one replica, one request in flight (``--concurrency 1``);
- ``one-cN``: one replica, ``--concurrency N``;
- ``lb-cN``: HAProxy over both replicas, ``--concurrency N``;
- ``urls-cN``: both replicas' URLs given to ``geco-score`` (no load balancer), ``--concurrency N``;

then once ``lb-cN`` while replica ``r0`` gets SIGTERM a third of the way through the job, exits,
is started again and rejoins. Every run's output is checked against the first ``one-c1`` run:
each item exactly once, in order, and the same results (``nfe``, ``ood``, ``converged``,
``ood_score``). Rates are items per second of the command's wall time (start to exit, its
process start included). Results: ``benchmarks/serving/results/score_scaleout.json``.

On a 2-core machine two one-thread replicas are the honest setup: the client, HAProxy and both
replicas share the cores, so the ratio says how much of the second core the job gets.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.serving.common import ROOT
from geco_server.launcher import Child, free_ports, launch, server_command, source_env, stop

RESULTS = ROOT / "benchmarks" / "serving" / "results" / "score_scaleout.json"
MT10 = "geco-metaworld-mt10"
PROMPTS = ("close the drawer", "slide the window open", "press the button", "open the door")
READY_TIMEOUT_S = 120.0
#: Scores equal but for float32 rounding: the batch an item is computed in depends on how the
#: job was cut and what was in flight with it.
FLOAT32_REL = 1e-5
#: HAProxy checks every replica this often (each answered within 1 s); two failures in a row mark
#: it down, one success up.
CHECK_INTER_MS = 250

HAPROXY_CONFIG = """\
# Written by benchmarks/serving/score_scaleout.py: HTTP on {port}, each replica
# health-checked on GET /readyz.
global
    stats socket {socket} mode 600 level admin
    maxconn 2000

defaults
    mode http
    timeout connect 1s
    timeout client 120s
    timeout server 120s
    timeout http-keep-alive 30s
    # A request refused (503), or whose replica is gone before it answered, goes to the other
    # one (scoring is idempotent); a body HAProxy holds whole can be sent again.
    option http-buffer-request
    retries 3
    option redispatch 1
    retry-on conn-failure empty-response response-timeout 503
    timeout check 1s
    default-server inter {inter}ms fastinter {inter}ms downinter {inter}ms fall 2 rise 1

frontend fe_http
    bind 127.0.0.1:{port}
    default_backend be_http

backend be_http
    balance leastconn
    option httpchk GET /readyz
    http-check expect status 200
{servers}
"""


def haproxy_binary() -> str | None:
    return shutil.which("haproxy") or (
        "/usr/sbin/haproxy" if Path("/usr/sbin/haproxy").exists() else None
    )


@dataclass
class LoadBalancer:
    """HAProxy on ``port`` over the replicas' HTTP ports (its stats on a Unix socket)."""

    process: subprocess.Popen[bytes]
    port: int
    socket_path: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def command(self, line: str) -> str:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.settimeout(5.0)
            sock.connect(str(self.socket_path))
            sock.sendall(line.encode() + b"\n")
            chunks = []
            while chunk := sock.recv(65536):
                chunks.append(chunk)
        return b"".join(chunks).decode()

    def status(self) -> dict[str, str]:
        """Each replica's state (``UP``, ``DOWN``, …) as HAProxy sees it."""
        lines = self.command("show stat").lstrip("# ").splitlines()
        header = lines[0].split(",")
        rows = [dict(zip(header, line.split(","), strict=False)) for line in lines[1:] if line]
        return {
            r["svname"]: r["status"] for r in rows if r["svname"] not in ("FRONTEND", "BACKEND")
        }

    def wait_up(self, names: Sequence[str], timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not all(self.status().get(n, "").startswith("UP") for n in names):
            if time.monotonic() > deadline:
                raise TimeoutError(f"haproxy: {names} not up: {self.status()}")
            time.sleep(0.05)  # the poll interval of a bounded wait

    def stop(self) -> None:
        stop(self.process, 10.0)


def start_load_balancer(ports: dict[str, int], workdir: Path) -> LoadBalancer:
    """HAProxy over ``{name: http_port}``; raises where there is no haproxy."""
    binary = haproxy_binary()
    if binary is None:
        raise RuntimeError("no haproxy (Debian: apt-get install haproxy)")
    (port,) = free_ports(1)
    socket_path = workdir / "haproxy.sock"
    servers = "\n".join(f"    server {n} 127.0.0.1:{p} check" for n, p in ports.items())
    config = workdir / "haproxy.cfg"
    config.write_text(
        HAPROXY_CONFIG.format(port=port, socket=socket_path, inter=CHECK_INTER_MS, servers=servers)
    )
    check = subprocess.run([binary, "-c", "-f", str(config)], capture_output=True, text=True)
    if check.returncode != 0:
        raise RuntimeError(f"haproxy -c: {check.stdout}{check.stderr}")
    with open(workdir / "haproxy.log", "wb") as log:
        process = subprocess.Popen(
            [binary, "-db", "-f", str(config)],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    lb = LoadBalancer(process, port, socket_path)
    deadline = time.monotonic() + 20
    while True:
        try:
            lb.status()
            return lb
        except OSError:
            if process.poll() is not None or time.monotonic() > deadline:
                lb.stop()
                raise RuntimeError("haproxy did not open its stats socket") from None
            time.sleep(0.05)  # the poll interval of a bounded wait


@dataclass
class ReplicaProcess:
    """A restartable server process on fixed loopback ports (HAProxy names them)."""

    name: str
    repository: Path
    flags: Sequence[str]
    workdir: Path
    http_port: int = 0
    grpc_port: int = 0
    child: Child | None = None
    starts: int = 0

    def __post_init__(self) -> None:
        self.http_port, self.grpc_port = free_ports(2)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def start(self) -> None:
        self.starts += 1
        args = server_command(self.repository, self.http_port, self.grpc_port, self.flags)
        log = self.workdir / f"{self.name}-{self.starts}.log"
        self.child = launch(
            args, log, http_port=self.http_port, grpc_port=self.grpc_port, env=source_env(ROOT)
        )

    def wait_ready(self) -> float:
        assert self.child is not None
        return self.child.wait_ready(READY_TIMEOUT_S)

    def stop(self, timeout_s: float = 40.0) -> int | None:
        return self.child.stop(timeout_s) if self.child is not None else None


def replica_flags(threads: int = 1) -> list[str]:
    return ["--threads", str(threads), "--log-format", "text", "--log-level", "warning"]


def write_recording(path: Path, items: int, state_dim: int = 39) -> Path:
    """``items`` Meta-World-shaped observations as JSON lines (state of width ``state_dim``)."""
    rng = np.random.default_rng(0)
    states = rng.normal(scale=0.2, size=(items, state_dim)).astype(np.float32)
    with path.open("w") as handle:
        for i, state in enumerate(states):
            obs = {"observation/state": state.tolist(), "prompt": PROMPTS[i % len(PROMPTS)]}
            handle.write(json.dumps(obs) + "\n")
    return path


def geco_score(
    recording: Path, output: Path, urls: Sequence[str], *flags: str
) -> subprocess.Popen[bytes]:
    """``geco-score`` (``python -m geco_client.score``) as a subprocess, not waited on."""
    args = [sys.executable, "-m", "geco_client.score", str(recording), "--output", str(output),
            "--no-progress", *(a for url in urls for a in ("--server", url)), *flags]  # fmt: skip
    return subprocess.Popen(
        args, env=source_env(ROOT), stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT
    )


@dataclass
class Run:
    variant: str
    seconds: float
    code: int
    summary: dict[str, Any] | None
    stderr: str
    results: list[dict[str, Any]]

    def rate(self) -> float:
        return len(self.results) / self.seconds


def run_score(
    recording: Path, output: Path, urls: Sequence[str], variant: str, flags: Sequence[str]
) -> Run:
    started = time.perf_counter()
    process = geco_score(recording, output, urls, *flags)
    out, err = process.communicate(timeout=900)
    seconds = time.perf_counter() - started
    return _run(variant, seconds, process.returncode, out, err, output)


def _run(variant: str, seconds: float, code: int, out: bytes, err: bytes, output: Path) -> Run:
    summary = json.loads(out) if out.strip() else None
    results = [json.loads(line) for line in output.read_text().splitlines()]
    return Run(variant, seconds, code, summary, err.decode(errors="replace"), results)


@dataclass(frozen=True)
class Comparison:
    """A run's output against the reference's: its exit code and items, each exactly once in
    order, items answered with an error, whether it is identical (every item, bit for bit) and
    which result keys are, the largest ``ood_score`` differences, whether it is equal but for
    float32 rounding, and whether ``geco-score``'s summaries are identical."""

    exit_code: int
    items: int
    exactly_once_in_order: bool
    errors: int
    identical: bool
    same: dict[str, bool]
    ood_score_max_abs_diff: float
    ood_score_max_rel_diff: float
    equal_to_float32: bool
    summary_identical: bool

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def compare(run: Run, reference: Run, items: int) -> Comparison:
    """Exactly once, in order, the same results as ``reference``."""
    indexes = [r["index"] for r in run.results]
    same = {
        key: all(
            a.get(key) == b.get(key) for a, b in zip(run.results, reference.results, strict=False)
        )
        for key in ("nfe", "ood", "converged", "ood_score")
    }  # bit for bit
    pairs = list(zip(run.results, reference.results, strict=False))
    diff = max((abs(a["ood_score"] - b["ood_score"]) for a, b in pairs), default=0.0)
    rel = max(
        (abs(a["ood_score"] / b["ood_score"] - 1) for a, b in pairs if b["ood_score"]), default=0.0
    )
    exact = ("index", "nfe", "ood", "converged", "episode_index", "frame_index", "error")
    return Comparison(
        exit_code=run.code,
        items=len(run.results),
        exactly_once_in_order=indexes == list(range(items)),
        errors=sum("error" in r for r in run.results),
        identical=len(run.results) == len(reference.results) and all(same.values()),
        same=same,
        ood_score_max_abs_diff=diff,
        ood_score_max_rel_diff=rel,
        # an item's score but for the float32 rounding of the batch it was computed in
        equal_to_float32=len(pairs) == items == len(reference.results)
        and all(all(a.get(k) == b.get(k) for k in exact) for a, b in pairs)
        and rel <= FLOAT32_REL,
        summary_identical=run.summary == reference.summary,
    )


#: What the restart thread recorded (``restart_mid_job``): seconds and items at SIGTERM and
#: back, the victim's exit code, or ``missed`` and why.
RestartEvents = dict[str, float | int | str | None]


@dataclass(frozen=True)
class Machine:
    """The machine the run shared: CPUs, platform, load averages before and after."""

    cpus: int | None
    platform: str
    shared: bool
    loadavg_1_5_15_before: tuple[float, float, float]
    loadavg_1_5_15_after: tuple[float, float, float]


@dataclass(frozen=True)
class Setup:
    """The job and the replicas behind it."""

    model: str
    items: int
    batch: int
    concurrency: int
    rounds: int
    replicas: int
    torch_threads_per_replica: int
    load_balancer: str


@dataclass(frozen=True)
class Ratios:
    """Median rates against each other (``one_replica_best``: the better one-replica one;
    the names are the JSON's keys)."""

    lb_cN_over_one_replica_best: float
    lb_cN_over_one_c1: float
    urls_cN_over_one_replica_best: float
    one_cN_over_one_c1: float


@dataclass(frozen=True)
class Restarted:
    """The restart run: its rate, the restart's events, ``geco-score``'s "sent again" lines,
    and its output against the reference (beside them in the JSON)."""

    items_per_s: float
    events: RestartEvents
    retries_reported: list[str]
    comparison: Comparison

    def to_json(self) -> dict[str, Any]:
        return {
            "items_per_s": self.items_per_s,
            "events": self.events,
            "retries_reported": self.retries_reported,
            **self.comparison.to_json(),
        }


@dataclass(frozen=True)
class Scaleout:
    """What ``--out`` holds: by variant every run's and the median rate, the ratios, every
    run's output (``variant#i``) against the reference, the restart run, and the target."""

    benchmark: str
    command: str
    machine: Machine
    setup: Setup
    items_per_s: dict[str, list[float]]
    median_items_per_s: dict[str, float]
    ratios: Ratios
    outputs: dict[str, Comparison]
    restart_mid_job: Restarted
    target: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["restart_mid_job"] = self.restart_mid_job.to_json()
        return out


def restart_mid_job(
    recording: Path,
    output: Path,
    lb: LoadBalancer,
    victim: ReplicaProcess,
    items: int,
    flags: Sequence[str],
) -> tuple[Run, RestartEvents]:
    """``lb-cN`` while ``victim`` gets SIGTERM a third of the way in and comes back."""
    started = time.perf_counter()
    process = geco_score(recording, output, [lb.url], *flags)
    events: RestartEvents = {}

    def restart() -> None:
        deadline = time.monotonic() + 300
        while _lines(output) < items // 3:
            if process.poll() is not None or time.monotonic() > deadline:
                events["missed"] = f"the job ended first ({_lines(output)} lines)"
                return
            time.sleep(0.02)  # the poll interval of a bounded wait
        events["sigterm_at_items"] = _lines(output)
        events["sigterm_s"] = time.perf_counter() - started
        t0 = time.monotonic()
        events["exit_code"] = victim.stop()
        events["stopped_in_s"] = time.monotonic() - t0
        victim.start()
        events["ready_in_s"] = victim.wait_ready()
        lb.wait_up([victim.name], 60)
        events["back_at_s"] = time.perf_counter() - started
        events["back_at_items"] = _lines(output)

    thread = threading.Thread(target=restart, daemon=True)
    thread.start()
    out, err = process.communicate(timeout=900)
    seconds = time.perf_counter() - started
    thread.join(timeout=300)
    return _run("lb-cN-restart", seconds, process.returncode, out, err, output), events


def _lines(path: Path) -> int:
    try:
        with path.open("rb") as handle:
            return sum(chunk.count(b"\n") for chunk in iter(lambda: handle.read(1 << 16), b""))
    except FileNotFoundError:
        return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--items", type=int, default=6000, help="observations in the job")
    parser.add_argument("--concurrency", type=int, default=4, help="N of the cN variants")
    parser.add_argument("--batch", type=int, default=256, help="geco-score --batch")
    parser.add_argument("--rounds", type=int, default=2, help="turns of every variant")
    parser.add_argument("--model", default=MT10, help="a model of models/ (default MT10)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--quick", action="store_true", help="a smoke run: 600 items, 1 round")
    args = parser.parse_args(argv)
    if args.quick:
        args.items, args.rounds = 600, 1
    if haproxy_binary() is None:
        print("no haproxy (Debian: apt-get install haproxy)", file=sys.stderr)
        return 2
    load_before = os.getloadavg()
    work = Path(tempfile.mkdtemp(prefix="score-scaleout-"))
    repository = work / "models"
    repository.mkdir()
    (repository / args.model).symlink_to(ROOT / "models" / args.model)
    recording = write_recording(work / "job.jsonl", args.items)
    flags = ["--seed", "0", "--batch", str(args.batch)]
    cn = [*flags, "--concurrency", str(args.concurrency)]
    replicas = [ReplicaProcess(f"r{i}", repository, replica_flags(), work) for i in range(2)]
    lb: LoadBalancer | None = None
    try:
        for replica in replicas:
            replica.start()
        for replica in replicas:
            replica.wait_ready()
        lb = start_load_balancer({r.name: r.http_port for r in replicas}, work)
        lb.wait_up([r.name for r in replicas])
        variants = {
            "one-c1": ([replicas[0].url], [*flags, "--concurrency", "1"]),
            "one-cN": ([replicas[0].url], cn),
            "lb-cN": ([lb.url], cn),
            "urls-cN": ([r.url for r in replicas], cn),
        }
        runs: dict[str, list[Run]] = {name: [] for name in variants}
        # a warm-up job on both replicas (first requests of a process are slower)
        run_score(recording, work / "warm.jsonl", [lb.url], "warm-up", cn)
        for round_ in range(args.rounds):
            order = list(variants)
            order = order[round_ % len(order) :] + order[: round_ % len(order)]
            for name in order:
                urls, vflags = variants[name]
                run = run_score(recording, work / f"{name}-{round_}.jsonl", urls, name, vflags)
                runs[name].append(run)
                print(f"{name}: {run.rate():.0f} items/s (exit {run.code})", flush=True)
        reference = runs["one-c1"][0]
        restarted, events = restart_mid_job(
            recording, work / "restart.jsonl", lb, replicas[0], args.items, cn
        )
        print(f"restart: {restarted.rate():.0f} items/s, {events}", flush=True)
    finally:
        if lb is not None:
            lb.stop()
        for replica in replicas:
            replica.stop()
    rates = {name: [r.rate() for r in rs] for name, rs in runs.items()}
    median = {name: float(np.median(v)) for name, v in rates.items()}
    single = max(median["one-c1"], median["one-cN"])
    result = Scaleout(
        benchmark="benchmarks/serving/score_scaleout.py",
        command="python -m benchmarks.serving.score_scaleout " + " ".join(argv or sys.argv[1:]),
        machine=Machine(
            cpus=os.cpu_count(),
            platform=platform.platform(),
            shared=True,
            loadavg_1_5_15_before=load_before,
            loadavg_1_5_15_after=os.getloadavg(),
        ),
        setup=Setup(
            model=args.model,
            items=args.items,
            batch=args.batch,
            concurrency=args.concurrency,
            rounds=args.rounds,
            replicas=2,
            torch_threads_per_replica=1,
            load_balancer="haproxy leastconn",
        ),
        items_per_s=rates,
        median_items_per_s=median,
        ratios=Ratios(
            lb_cN_over_one_replica_best=median["lb-cN"] / single,
            lb_cN_over_one_c1=median["lb-cN"] / median["one-c1"],
            urls_cN_over_one_replica_best=median["urls-cN"] / single,
            one_cN_over_one_c1=median["one-cN"] / median["one-c1"],
        ),
        outputs={
            f"{r.variant}#{i}": compare(r, reference, args.items)
            for rs in runs.values()
            for i, r in enumerate(rs)
        },
        restart_mid_job=Restarted(
            items_per_s=restarted.rate(),
            events=events,
            retries_reported=[
                line for line in restarted.stderr.splitlines() if "sent again" in line
            ],
            comparison=compare(restarted, reference, args.items),
        ),
        target={"lb_over_one_replica": 1.5},
    ).to_json()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: result[k] for k in ("median_items_per_s", "ratios")}, indent=2))
    print(json.dumps(result["restart_mid_job"], indent=2))
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
