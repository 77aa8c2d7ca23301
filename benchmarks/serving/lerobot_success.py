"""Episode success through LeRobot's stock ``RobotClient`` beside ``geco-robot``'s, same tasks
and layout seeds, one server.

- ``geco-robot``: ``geco-robot grpc://… --warm-start`` (replans every ``steps_per_call`` = 8
  of 16 actions, each warm-started from the unexecuted rest);
- ``lerobot``: LeRobot's own client (``tests/lerobot/run_robot_client.py`` in a side
  environment, ``benchmarks/serving/lerobot_side.py``: 0.4.4 by default, ``--lerobot 0.3`` for
  0.3.3) with ``--actions_per_chunk=8``, driving the
  Meta-World robot of ``tests/lerobot/lerobot_robot_metaworld``; the server warm-starts its
  replans the same way. LeRobot's similarity filter (atol 1) drops the observations sent
  while the queue is half full, so it replans when the 8 actions run out, as ``geco-robot``.

Both run the layout seeds ``EVAL_SEED_BASE + 0 … episodes − 1`` of every task, up to 200
steps an episode; the noise seeds are the server's own on the LeRobot path, ``geco eval``'s on
``geco-robot``'s. Prints per-task success of both and the difference (target: within 5
points). CPU-heavy: run it with ``nice`` and few episodes::

    nice -n 10 python -m benchmarks.serving.lerobot_success --episodes 3 [--tasks mt10] [--robots 4]
        [--lerobot 0.3]

``--robots 4`` runs four LeRobot clients at once (four tasks) and reports how many scheduler
steps computed more than one row (``geco_batch_size``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

from benchmarks.serving import lerobot_side
from benchmarks.serving.common import ROOT
from benchmarks.serving.lerobot_side import SIDES, Side
from geco_client.sim.envs import resolve_tasks
from geco_server.launcher import free_ports, launch, server_command, source_env


@dataclass(frozen=True)
class TaskSuccess:
    """One task's success rate on each path."""

    task: str
    geco_robot: float
    lerobot: float


@dataclass(frozen=True)
class SuccessReport:
    """What ``--json`` writes: the episodes and concurrent LeRobot clients, LeRobot's release,
    every task's success, the mean gap (percentage points, LeRobot − ours), and the scheduler
    steps the LeRobot clients made, all and those batching more than one row."""

    episodes: int
    robots: int
    lerobot: str
    tasks: list[TaskSuccess]
    gap_points: float
    lerobot_steps: float
    lerobot_steps_batched: float

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


MODEL = "geco-metaworld-mt10"


def geco_robot(
    grpc_port: int, tasks: tuple[str, ...], episodes: int, out: Path
) -> dict[str, float]:
    command = [
        sys.executable, "-m", "geco_client.sim.robot", f"grpc://127.0.0.1:{grpc_port}",
        "--task", ",".join(tasks), "--episodes", str(episodes), "--warm-start", "--quiet",
        "--model", MODEL, "--json", str(out),
    ]  # fmt: skip
    subprocess.run(
        command, check=True, env=source_env(ROOT), timeout=3600, stdout=subprocess.DEVNULL
    )
    report = json.loads(out.read_text())
    return {task: t["success"] for task, t in report["per_task"].items()}


def lerobot(
    side: Side, port: int, tasks: tuple[str, ...], episodes: int, workdir: Path, robots: int
) -> dict[str, float]:
    """Each task's episodes by one client process, ``robots`` processes at a time."""
    success: dict[str, float] = {}
    for first in range(0, len(tasks), robots):
        group = tasks[first : first + robots]
        started = [
            (task, lerobot_side.start(
                side, f"127.0.0.1:{port}", workdir / task, task,
                model=MODEL, episodes=episodes, fps=200,
            ))
            for task in group
        ]  # fmt: skip
        for task, process in started:
            run = lerobot_side.finish(process, workdir / task, timeout_s=1800)
            if run.returncode != 0 or len(run.episodes) != episodes:
                raise RuntimeError(f"{task}: the stock client failed:\n{run.log[-3000:]}")
            success[task] = sum(bool(e["success"]) for e in run.episodes) / episodes
    return success


def batch_rows(http_port: int) -> tuple[float, float]:
    """``geco_batch_size`` of the model so far: scheduler steps, and those with > 1 row."""
    with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/metrics", timeout=10) as reply:
        text = reply.read().decode()
    steps = one = 0.0
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.labels.get("model") != MODEL:
                continue
            if sample.name == "geco_batch_size_count":
                steps = sample.value
            elif sample.name == "geco_batch_size_bucket" and sample.labels.get("le") == "1.0":
                one = sample.value
    return steps, steps - one


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="mt10")
    parser.add_argument("--episodes", type=int, default=3, help="per task and path")
    parser.add_argument("--robots", type=int, default=1, help="LeRobot clients at once")
    parser.add_argument("--lerobot", choices=sorted(SIDES), default="0.4", help="release line")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    side = SIDES[args.lerobot]
    if not side.present:
        print(side.absent_reason(), file=sys.stderr)
        return 2
    tasks = resolve_tasks(args.tasks)
    http_port, grpc_port, lerobot_port = free_ports(3)
    flags = ["--threads", "1", "--log-level", "warning", "--log-format", "text",
             "--lerobot-port", str(lerobot_port)]  # fmt: skip
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        child = launch(
            server_command(ROOT / "models", http_port, grpc_port, flags),
            work / "server.log",
            http_port=http_port,
            grpc_port=grpc_port,
            env=source_env(ROOT),
        )
        try:
            child.wait_ready()
            ours = geco_robot(grpc_port, tasks, args.episodes, work / "geco-robot.json")
            before = batch_rows(http_port)
            theirs = lerobot(
                side, lerobot_port, tasks, args.episodes, work / "lerobot", args.robots
            )
            after = batch_rows(http_port)
        finally:
            child.stop()
    rows: list[TaskSuccess] = []
    print(f"{args.episodes} episodes per task and path (layout seeds from EVAL_SEED_BASE)")
    print(f"| task | geco-robot | LeRobot {side.release} RobotClient |")
    print("|---|---:|---:|")
    for task in tasks:
        rows.append(TaskSuccess(task, ours[task], theirs[task]))
        print(f"| {task} | {ours[task]:.2f} | {theirs[task]:.2f} |")
    mean_ours = sum(ours.values()) / len(tasks)
    mean_theirs = sum(theirs.values()) / len(tasks)
    gap = round(100 * (mean_theirs - mean_ours), 1)
    print(
        f"mean success: geco-robot {mean_ours:.3f}, LeRobot {mean_theirs:.3f} "
        f"({gap:+.1f} points; target within 5), {len(tasks) * args.episodes} episodes each, "
        f"{time.perf_counter() - started:.0f} s"
    )
    steps, batched = after[0] - before[0], after[1] - before[1]
    print(
        f"LeRobot clients {args.robots} at once: {steps:.0f} scheduler steps, {batched:.0f} of "
        "them with more than one row (geco_batch_size)"
    )
    if args.json:
        report = SuccessReport(
            episodes=args.episodes,
            robots=args.robots,
            lerobot=side.release,
            tasks=rows,
            gap_points=gap,
            lerobot_steps=steps,
            lerobot_steps_batched=batched,
        )
        args.json.write_text(json.dumps(report.to_json(), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
