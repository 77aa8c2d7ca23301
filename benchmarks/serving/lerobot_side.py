"""Runs LeRobot's own ``RobotClient`` (``run_robot_client.py``) in the side environment against
a server's LeRobot port, driving the Meta-World robot of ``lerobot_robot_metaworld``."""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from geco_client.sim.envs import EVAL_SEED_BASE, PROMPTS

RUNNER = Path(__file__).resolve().parent / "run_robot_client.py"


@dataclass
class ClientRun:
    returncode: int
    log: str
    episodes: list[dict[str, object]]


def command(
    python: Path,
    target: str,
    workdir: Path,
    task: str,
    *,
    model: str = "geco-metaworld-mt10",
    episodes: int = 1,
    seed: int = EVAL_SEED_BASE,
    actions_per_chunk: int = 8,
    fps: int = 100,
    state_dim: int = 39,
    camera: str = "",
) -> list[str]:
    """The stock client's command line (plus the robot's own ``--robot.*`` flags)."""
    return [
        str(python), str(RUNNER),
        "--robot.type=metaworld", f"--robot.task={task}", f"--robot.seed={seed}",
        f"--robot.episodes={episodes}", f"--robot.state_dim={state_dim}",
        f"--robot.camera={camera}", f"--robot.result_file={workdir / 'episodes.jsonl'}",
        f"--robot.calibration_dir={workdir / 'calibration'}",
        f"--server_address={target}", "--policy_type=act",
        f"--pretrained_name_or_path={model}", f"--actions_per_chunk={actions_per_chunk}",
        f"--task={PROMPTS[task]}", f"--fps={fps}",
    ]  # fmt: skip


def start(
    python: Path, target: str, workdir: Path, task: str, **options: object
) -> subprocess.Popen[bytes]:
    """Start one client process (its logs/ and episodes.jsonl in ``workdir``)."""
    workdir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("PYTHONPATH", None)
    with open(workdir / "client.log", "wb") as log:
        return subprocess.Popen(
            command(python, target, workdir, task, **options),  # type: ignore[arg-type]
            cwd=workdir,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
        )


def finish(process: subprocess.Popen[bytes], workdir: Path, timeout_s: float) -> ClientRun:
    """Wait for ``process`` (killed past ``timeout_s``); its exit code, log and episodes."""
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout=10)
    results = workdir / "episodes.jsonl"
    episodes = (
        [json.loads(line) for line in results.read_text().splitlines()] if results.exists() else []
    )
    log = (workdir / "client.log").read_text(errors="replace")
    return ClientRun(process.returncode, log, episodes)


def run(
    python: Path, target: str, workdir: Path, task: str, timeout_s: float = 300.0, **options: object
) -> ClientRun:
    return finish(start(python, target, workdir, task, **options), workdir, timeout_s)
