"""LeRobot's own ``RobotClient`` in its side environments, run against a server's LeRobot port.

Two release lines, each in a venv of its own (git-ignored, built by a make target):

- ``0.4``: lerobot 0.4.4 in ``.venv-lerobot`` (``make lerobot-async-venv``); the client is
  ``lerobot.async_inference.robot_client``, its messages ``lerobot.async_inference.helpers``;
- ``0.3``: lerobot 0.3.3 in ``.venv-lerobot03`` (``make lerobot03-async-venv``); the client is
  ``lerobot.scripts.server.robot_client``, its messages ``lerobot.scripts.server.helpers``.

:func:`start` runs ``tests/lerobot/run_robot_client.py`` (the stock client's command, with the
Meta-World robot of ``tests/lerobot/lerobot_robot_metaworld`` registered) in one of them.
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from geco_client.sim.envs import EVAL_SEED_BASE, PROMPTS

ROOT = Path(__file__).resolve().parents[2]
RUNNER = ROOT / "tests" / "lerobot" / "run_robot_client.py"


@dataclass(frozen=True)
class Side:
    """One LeRobot release line's side environment."""

    line: str  # "0.4" or "0.3"
    release: str  # the pinned lerobot version
    venv: Path
    marker: str  # the file its make target writes last
    target: str  # the make target that builds it
    helpers: str  # the module of its message classes
    client: str  # the module of its RobotClient (``python -m …``)

    @property
    def python(self) -> Path:
        return self.venv / "bin" / "python"

    @property
    def present(self) -> bool:
        return (self.venv / self.marker).exists()

    def absent_reason(self) -> str:
        return (
            f"LeRobot {self.line}.x's side environment is absent: `make {self.target}` builds "
            f"{self.venv.name} (lerobot {self.release}, its async client and Meta-World)"
        )


SIDES = {
    "0.4": Side(
        "0.4",
        "0.4.4",
        ROOT / ".venv-lerobot",
        ".async-installed",
        "lerobot-async-venv",
        "lerobot.async_inference.helpers",
        "lerobot.async_inference.robot_client",
    ),
    "0.3": Side(
        "0.3",
        "0.3.3",
        ROOT / ".venv-lerobot03",
        ".installed",
        "lerobot03-async-venv",
        "lerobot.scripts.server.helpers",
        "lerobot.scripts.server.robot_client",
    ),
}


@dataclass
class ClientRun:
    returncode: int
    log: str
    episodes: list[dict[str, object]]


def side_env() -> dict[str, str]:
    """The side process's environment: ours, less PYTHONPATH, with MuJoCo on EGL."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("PYTHONPATH", None)
    return env


def command(
    side: Side,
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
    """The stock client's command line (plus the robot's own ``--robot.*`` flags). 0.3.x
    checks the robot's cameras against the policy's Hub config unless told not to."""
    line = [
        str(side.python), str(RUNNER),
        "--robot.type=metaworld", f"--robot.task={task}", f"--robot.seed={seed}",
        f"--robot.episodes={episodes}", f"--robot.state_dim={state_dim}",
        f"--robot.camera={camera}", f"--robot.result_file={workdir / 'episodes.jsonl'}",
        f"--robot.calibration_dir={workdir / 'calibration'}",
        f"--server_address={target}", "--policy_type=act",
        f"--pretrained_name_or_path={model}", f"--actions_per_chunk={actions_per_chunk}",
        f"--task={PROMPTS[task]}", f"--fps={fps}",
    ]  # fmt: skip
    if side.line == "0.3":
        line.append("--verify_robot_cameras=false")
    return line


def start(
    side: Side, target: str, workdir: Path, task: str, **options: object
) -> subprocess.Popen[bytes]:
    """Start one client process (its logs/ and episodes.jsonl in ``workdir``)."""
    workdir.mkdir(parents=True, exist_ok=True)
    with open(workdir / "client.log", "wb") as log:
        return subprocess.Popen(
            command(side, target, workdir, task, **options),  # type: ignore[arg-type]
            cwd=workdir,
            env=side_env(),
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
    side: Side, target: str, workdir: Path, task: str, timeout_s: float = 300.0, **options: object
) -> ClientRun:
    return finish(start(side, target, workdir, task, **options), workdir, timeout_s)
