"""Server start-to-ready time and resident memory, for one checkout or several side by side.

Each run starts ``python -m geco_server.main --model-repository MODELS --http-port P
--grpc-port Q`` (free loopback ports) as a fresh process, polls ``GET /readyz`` until it
answers 200 (bounded wait), and records the seconds from spawn to ready and the process's
``VmRSS`` / ``VmHWM`` from ``/proc/<pid>/status`` at that moment; then SIGTERM and wait. The
server runs under a small ``-c`` wrapper that, when the process exits, writes which ``geco``
and ``geco_server`` files were imported and how many modules were loaded (and whether
``geco.training`` and ``tqdm`` were among them), so each figure is known to come from the
checkout it is labelled with.

A checkout runs from its own tree: the child's working directory is the tree and its
``PYTHONPATH`` is ``TREE:TREE/server:TREE/client``, both ahead of the editable install's
finder (which sits at the end of ``sys.meta_path``). Trees take turns run by run (one
unmeasured warm-up each first, which also writes their bytecode caches), so drift on a shared
machine hits them alike. Medians over ``--runs``:

    git worktree add /tmp/before eabd9f7
    python -m benchmarks.serving.startup --tree before=/tmp/before --tree after=.
    git worktree remove --force /tmp/before
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from geco_server.launcher import free_ports, launch, source_env

ROOT = Path(__file__).resolve().parents[2]
RESULTS = Path(__file__).resolve().parent / "results" / "startup.json"
#: Modules whose presence in the server process is reported.
WATCHED = ("geco.training", "tqdm", "torch.distributed", "geco.data")

#: Runs the server module as ``python -m`` would, and at exit reports what it imported.
WRAPPER = """
import atexit, json, runpy, sys
report, watched, argv = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3:]
def _report():
    mods = dict(sys.modules)
    with open(report, "w") as f:
        json.dump({
            "geco": getattr(mods.get("geco"), "__file__", None),
            "geco_server": getattr(mods.get("geco_server"), "__file__", None),
            "geco_client": getattr(mods.get("geco_client"), "__file__", None),
            "modules": len(mods),
            "watched": {name: name in mods for name in watched},
        }, f)
atexit.register(_report)
sys.argv = ["geco_server.main", *argv]
runpy.run_module("geco_server.main", run_name="__main__", alter_sys=True)
"""


@dataclass(frozen=True)
class StartRun:
    """One start: seconds to ready, RSS and peak RSS (MiB) then, the exit code after SIGTERM,
    and what the wrapper reported (the packages' files, the module count, ``WATCHED``)."""

    ready_s: float
    rss_mib: float
    hwm_mib: float
    exit_code: int | None
    geco: str | None
    geco_server: str | None
    geco_client: str | None
    modules: int
    watched: dict[str, bool]

    def rounded(self) -> StartRun:
        """The floats to 3 decimals, as the JSON keeps them."""
        return replace(
            self,
            ready_s=round(self.ready_s, 3),
            rss_mib=round(self.rss_mib, 3),
            hwm_mib=round(self.hwm_mib, 3),
        )


@dataclass(frozen=True)
class TreeSummary:
    """One checkout's medians over its runs, and the runs."""

    tree: str
    revision: str
    geco: str | None
    geco_server: str | None
    geco_client: str | None
    ready_s_median: float
    rss_mib_median: float
    hwm_mib_median: float
    modules_median: float
    watched: dict[str, bool]
    runs: list[StartRun]


@dataclass(frozen=True)
class Machine:
    cpus: int | None
    python: str
    platform: str


@dataclass(frozen=True)
class StartupResults:
    """What ``startup.json`` holds (``to_json``)."""

    command: str
    models: str
    runs: int
    warmup: int
    machine: Machine
    trees: dict[str, TreeSummary]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def proc_status(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM of ``pid`` in MiB."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024  # kB
    return out


def one_run(tree: Path, models: Path, timeout_s: float, workdir: Path) -> StartRun:
    http_port, grpc_port = free_ports(2)
    report = workdir / f"report-{http_port}.json"
    log_path = workdir / f"server-{http_port}.log"
    args = ["--model-repository", str(models), "--http-port", str(http_port)]
    args += ["--grpc-port", str(grpc_port), "--host", "127.0.0.1"]
    cmd = [sys.executable, "-c", WRAPPER, str(report), json.dumps(WATCHED), *args]
    child = launch(cmd, log_path, http_port=http_port, env=source_env(tree), cwd=tree)
    proc = child.process
    try:
        ready_s = child.wait_ready(timeout_s)
        memory = proc_status(proc.pid)
    finally:
        child.stop(60)
    if not report.is_file():
        raise RuntimeError(f"the server left no import report (exit {proc.returncode})")
    imported = json.loads(report.read_text())
    expected = {
        "geco": tree / "geco",
        "geco_server": tree / "server" / "geco_server",
        "geco_client": tree / "client" / "geco_client",
    }
    for name, where in expected.items():
        path = imported[name]
        if path is None or Path(path).resolve().parent != where.resolve():
            raise RuntimeError(f"{name} came from {path}, not from the tree {where}")
    return StartRun(
        ready_s=ready_s,
        rss_mib=memory["VmRSS"],
        hwm_mib=memory["VmHWM"],
        exit_code=proc.returncode,
        **imported,
    )


def _revision(tree: Path) -> str:
    def git(*args: str) -> str:
        done = subprocess.run(["git", *args], cwd=tree, capture_output=True, text=True)
        return done.stdout.strip()

    commit = git("rev-parse", "--short", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", "geco", "server", "client")
    return commit + ("+changes" if dirty else "") if commit else "unknown"


def measure(
    trees: dict[str, Path], models: Path, runs: int, warmup: int, timeout_s: float
) -> StartupResults:
    per_tree: dict[str, list[StartRun]] = {label: [] for label in trees}
    with tempfile.TemporaryDirectory(prefix="geco-startup-") as tmp:
        workdir = Path(tmp)
        for _ in range(warmup):
            for tree in trees.values():
                one_run(tree, models, timeout_s, workdir)
        for i in range(runs):
            order = list(trees.items())
            order = order[i % len(order) :] + order[: i % len(order)]  # rotate who goes first
            for label, tree in order:
                per_tree[label].append(one_run(tree, models, timeout_s, workdir))
                last = per_tree[label][-1]
                print(
                    f"{label} run {i + 1}/{runs}: ready {last.ready_s:.2f} s, "
                    f"RSS {last.rss_mib:.0f} MiB, {last.modules} modules",
                    file=sys.stderr,
                )
    summary = {}
    for label, rows in per_tree.items():
        summary[label] = TreeSummary(
            tree=str(trees[label]),
            revision=_revision(trees[label]),
            geco=rows[0].geco,
            geco_server=rows[0].geco_server,
            geco_client=rows[0].geco_client,
            ready_s_median=round(statistics.median(r.ready_s for r in rows), 3),
            rss_mib_median=round(statistics.median(r.rss_mib for r in rows), 1),
            hwm_mib_median=round(statistics.median(r.hwm_mib for r in rows), 1),
            modules_median=statistics.median(r.modules for r in rows),
            watched=rows[0].watched,
            runs=[r.rounded() for r in rows],
        )
    return StartupResults(
        command="python -m geco_server.main --model-repository MODELS --http-port P "
        "--grpc-port Q --host 127.0.0.1",
        models=str(models),
        runs=runs,
        warmup=warmup,
        machine=Machine(
            cpus=os.cpu_count(), python=platform.python_version(), platform=platform.platform()
        ),
        trees=summary,
    )


def markdown_table(results: StartupResults) -> str:
    rows = [
        "| tree | revision | ready s (median) | RSS MiB (median) | peak RSS MiB | modules "
        "| geco.training loaded | tqdm loaded |",
        "|---|---|---:|---:|---:|---:|---|---|",
    ]
    for label, t in results.trees.items():
        w = t.watched
        rows.append(
            f"| {label} | {t.revision} | {t.ready_s_median:.2f} | {t.rss_mib_median:.0f} "
            f"| {t.hwm_mib_median:.0f} | {t.modules_median:.0f} | {w['geco.training']} "
            f"| {w['tqdm']} |"
        )
    return "\n".join(rows) + "\n"


def _tree(spec: str) -> tuple[str, Path]:
    label, sep, path = spec.rpartition("=")
    tree = Path(path if sep else spec).resolve()
    if not (tree / "geco").is_dir() or not (tree / "server" / "geco_server").is_dir():
        raise argparse.ArgumentTypeError(f"{tree} is not a checkout (no geco/, server/)")
    return (label if sep else tree.name), tree


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--tree",
        action="append",
        type=_tree,
        metavar="[LABEL=]DIR",
        help="a checkout to measure (repeatable; default: this one, labelled 'current')",
    )
    parser.add_argument("--models", type=Path, default=ROOT / "models", help="model repository")
    parser.add_argument("--runs", type=int, default=5, help="measured runs per tree (default 5)")
    parser.add_argument("--warmup", type=int, default=1, help="unmeasured runs per tree first")
    parser.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for ready")
    parser.add_argument("--out", type=Path, default=RESULTS, help="the JSON to write")
    args = parser.parse_args(argv)
    trees = dict(args.tree or [("current", ROOT)])
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    results = measure(trees, args.models.resolve(), args.runs, args.warmup, args.timeout)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results.to_json(), indent=2) + "\n")
    print(markdown_table(results), end="")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
