"""Expert demonstrations with fresh layouts, successful episodes only, as a geco dataset.

Each task tries layout seeds ``seed, seed + 1, …`` in rounds until it has the requested number
of successes (or ``attempts_factor ×`` that many tries). Every episode is a pure function of its
seed, so the kept set — the successes with the smallest seeds — is the same for any number of
worker processes. A demonstration ends at the first step whose ``info["success"]`` is set;
evaluation stops there too.

``fmt="lerobot"`` writes a LeRobot v3.0 dataset instead (``geco.lerobot.writer``):
``observation.state``, ``action``, the prompt as the task, at :data:`CONTROL_FPS`. ``cameras``
renders each step from those Meta-World cameras (``corner``, ``topview``, …) at ``image_size``
pixels square, as ``observation.images.<camera>`` (videos) in LeRobot's format and as image
features ``observation/images/<camera>`` in ours. Rendering is offscreen (``MUJOCO_GL``, egl by
default, set before the simulator is imported).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from geco.config import ObservationFeature
from geco.data import DatasetWriter
from geco.sim.camera import image_key, render
from geco.sim.envs import (
    ACTION_DIM,
    EVAL_SEED_BASE,
    PROMPTS,
    PROPRIO_DIM,
    STATE_DIM,
    STATE_KEY,
    TaskEnv,
    expert,
    features,
)

BLOCK = 5  # episodes per job: the granularity of work sharing and of the progress bar
#: Meta-World's control rate: frame_skip 5 × MuJoCo timestep 2.5 ms = 12.5 ms per step.
CONTROL_FPS = 80
FORMATS = ("geco", "lerobot")
_ENVS: dict[str, TaskEnv] = {}


@dataclass(frozen=True)
class Demo:
    task: str
    seed: int
    states: np.ndarray  # [L, 39] float32, the state before each action
    actions: np.ndarray  # [L, 4] float32, clipped to the action space
    #: camera → [ceil(L / render_every), S, S, 3] uint8: the frame before every K-th action
    images: dict[str, np.ndarray] = field(default_factory=dict)


def _attempt_block(
    task: str,
    seeds: Sequence[int],
    max_steps: int,
    cameras: Sequence[str] = (),
    size: int = 64,
    render_every: int = 1,
) -> tuple[list[Demo], int]:
    """Run the expert on each seed; the successful demos and the steps simulated. A success
    is replayed to render its frames, so failed attempts cost no rendering."""
    from geco.sim.envs import quiet_experts

    quiet_experts()
    if task not in _ENVS:  # one env per task and process: building one takes ~0.2 s
        _ENVS[task] = TaskEnv(task)
    env, policy = _ENVS[task], expert(task)
    demos, steps = [], 0
    for seed in seeds:
        state = env.reset(seed)
        states, actions, success = [], [], False
        for _ in range(min(max_steps, env.max_path_length)):
            action = np.clip(policy.get_action(state), -1.0, 1.0).astype(np.float32)
            states.append(state.astype(np.float32))
            actions.append(action)
            state, success = env.step(action)
            if success:
                break
        steps += len(actions)
        if success:
            demo = Demo(task, int(seed), np.stack(states), np.stack(actions))
            rendered = _render_frames(env, demo, cameras, size, render_every) if cameras else demo
            if rendered is not None:
                demos.append(rendered)
    return demos, steps


def _render_frames(
    env: TaskEnv, demo: Demo, cameras: Sequence[str], size: int, every: int
) -> Demo | None:
    """``demo`` replayed (its seed and actions) with each camera's frame before every
    ``every``-th action (``[ceil(L / every), S, S, 3]``), or None if the replay fails.

    The replay's states are kept: a fresh env's first reset reads some objects a step stale
    (door-open's handle), a later reset of the same seed does not; the scene is the same."""
    state = env.reset(demo.seed)
    states, success = [], False
    frames: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
    for step, action in enumerate(demo.actions):
        states.append(state.astype(np.float32))
        if step % every == 0:
            for camera in cameras:
                frames[camera].append(render(env, camera, size))
        state, success = env.step(action)
    if not success:
        return None
    images = {c: np.stack(f) for c, f in frames.items()}
    return replace(demo, states=np.stack(states), images=images)


#: MUJOCO_GL as it was when this process first imported mujoco (None: not imported yet).
_GL_AT_IMPORT: str | None = None


def _offscreen() -> None:
    """Offscreen rendering (egl unless MUJOCO_GL says otherwise), noted before mujoco loads."""
    global _GL_AT_IMPORT
    os.environ.setdefault("MUJOCO_GL", "egl")  # here, and in spawned workers
    if "mujoco" not in sys.modules:
        _GL_AT_IMPORT = os.environ["MUJOCO_GL"]


Job = tuple[str, tuple[int, ...], int, tuple[str, ...], int, int]


def _job(args: Job) -> tuple[str, list[Demo], int, int]:
    task, seeds, max_steps, cameras, size, every = args
    demos, steps = _attempt_block(task, seeds, max_steps, cameras, size, every)
    return task, demos, len(seeds), steps


def _run_jobs(jobs: list[Job], workers: int) -> Iterator[tuple[str, list[Demo], int, int]]:
    rendering = any(job[3] for job in jobs)
    if rendering and "mujoco" in sys.modules and os.environ.get("MUJOCO_GL") != _GL_AT_IMPORT:
        # MuJoCo picked its GL backend when this process imported it: render in a fresh one.
        workers = max(workers, 1)
        with mp.get_context("spawn").Pool(workers) as pool:
            yield from pool.imap_unordered(_job, jobs)
        return
    if workers <= 1:
        yield from map(_job, jobs)
        return
    with mp.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(_job, jobs)


def collect(
    tasks: Sequence[str],
    episodes: int,
    output: str | os.PathLike[str],
    seed: int = 0,
    workers: int = 1,
    max_steps: int = 500,
    attempts_factor: int = 3,
    progress: bool = True,
    fmt: str = "geco",
    cameras: Sequence[str] = (),
    image_size: int = 64,
    render_every: int = 1,
    proprio: bool = False,
) -> dict[str, object]:
    """Collect ``episodes`` successful demos per task into the dataset folder ``output``
    (``fmt``: ``geco`` or ``lerobot``; ``cameras``: Meta-World cameras to render, before every
    ``render_every``-th action; ``proprio``: the state is hand xyz + gripper only)."""
    if render_every < 1:
        raise ValueError(f"render_every must be ≥ 1, got {render_every}")
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; use one of {', '.join(FORMATS)}")
    if cameras and image_size < 16:
        raise ValueError(f"image_size must be at least 16 pixels, got {image_size}")
    if cameras:
        _offscreen()
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1, got {episodes}")
    if not 0 <= seed < EVAL_SEED_BASE - attempts_factor * episodes:
        raise ValueError(
            f"demonstration seeds must stay below {EVAL_SEED_BASE} (the evaluation layouts); "
            f"got --seed {seed}"
        )
    unknown = [t for t in tasks if t not in PROMPTS]
    if unknown:
        raise ValueError(f"unknown tasks {unknown}")
    started = time.perf_counter()
    kept: dict[str, list[Demo]] = {t: [] for t in tasks}
    tried = dict.fromkeys(tasks, 0)
    steps = dict.fromkeys(tasks, 0)
    bar = tqdm(total=episodes * len(tasks), desc="collect", unit="demo", disable=not progress)
    while True:
        jobs: list[Job] = []
        for task in tasks:
            need = episodes - len(kept[task])
            budget = attempts_factor * episodes - tried[task]
            first = seed + tried[task]
            count = min(need, budget)
            for start in range(0, count, BLOCK):
                block = range(first + start, first + min(start + BLOCK, count))
                jobs.append(
                    (task, tuple(block), max_steps, tuple(cameras), image_size, render_every)
                )
            tried[task] += max(count, 0)
        if not jobs:
            break
        for task, demos, _, simulated in _run_jobs(jobs, workers):
            kept[task] += demos
            steps[task] += simulated
            bar.update(min(len(demos), episodes - (len(kept[task]) - len(demos))))
    bar.close()
    add, save = _writer(fmt, cameras, image_size, render_every, proprio)
    per_task: dict[str, dict[str, float | int]] = {}
    seeds: dict[str, list[int]] = {}
    for task in tasks:
        demos = sorted(kept[task], key=lambda d: d.seed)[:episodes]
        if not demos:
            raise ValueError(f"{task}: the expert succeeded on none of {tried[task]} layouts")
        for demo in demos:
            add(demo)
        seeds[task] = [d.seed for d in demos]
        per_task[task] = {
            "episodes": len(demos),
            "attempts": tried[task],
            "expert_success": round(len(kept[task]) / max(tried[task], 1), 4),
            "mean_length": round(float(np.mean([len(d.actions) for d in demos])), 1),
        }
    seconds = time.perf_counter() - started
    total_steps = sum(steps.values())
    info = {
        "source": "geco.sim.collect",
        "tasks": list(tasks),
        "seed": seed,
        "max_steps": max_steps,
        "seeds": seeds,
        "per_task": per_task,
        "format": fmt,
        "cameras": list(cameras),
        "image_size": image_size if cameras else None,
        "render_every": render_every if cameras else None,
        "state": "proprio" if proprio else "full",
    }
    folder = save(output, info)
    return {
        "output": str(folder),
        "format": fmt,
        "episodes": sum(int(v["episodes"]) for v in per_task.values()),
        "steps_simulated": total_steps,
        "seconds": round(seconds, 2),
        "steps_per_second": round(total_steps / max(seconds, 1e-9), 1),
        "per_task": per_task,
    }


def _held(demo: Demo, every: int) -> dict[str, np.ndarray]:
    """Each camera's frames at every step: a rendered frame held until the next one."""
    length = len(demo.actions)
    return {c: np.repeat(f, every, axis=0)[:length] for c, f in demo.images.items()}


def _writer(
    fmt: str, cameras: Sequence[str], size: int, every: int = 1, proprio: bool = False
) -> tuple[Callable[[Demo], None], Callable[[str | os.PathLike[str], dict[str, Any]], Path]]:
    """(add a demo, save with provenance ``info``) for the dataset format ``fmt``. Frames
    rendered every ``every`` steps are held in between (the format has a frame per step);
    ``proprio`` keeps the state's first :data:`PROPRIO_DIM` entries."""
    state_dim = PROPRIO_DIM if proprio else STATE_DIM
    if fmt == "lerobot":
        from geco.lerobot.writer import LeRobotWriter

        keys = {c: f"observation.images.{c}" for c in cameras}
        robot = LeRobotWriter(
            CONTROL_FPS,
            {"observation.state": state_dim, "action": ACTION_DIM},
            {keys[c]: (size, size) for c in cameras},
            robot_type="sawyer",
        )

        def add_lerobot(demo: Demo) -> None:
            states = demo.states[:, :state_dim]
            vectors = {"observation.state": states, "action": demo.actions}
            images = {keys[c]: f for c, f in _held(demo, every).items()}
            robot.add_episode(vectors, PROMPTS[demo.task], images)

        def save_lerobot(output: str | os.PathLike[str], info: dict[str, Any]) -> Path:
            folder = robot.save(output)
            (folder / "meta" / "geco_collect.json").write_text(json.dumps(info, indent=2) + "\n")
            return folder

        return add_lerobot, save_lerobot
    image_features = [
        ObservationFeature(key=image_key(c), kind="image", dtype="uint8", shape=(size, size, 3))
        for c in cameras
    ]
    writer = DatasetWriter([*features(state_dim), *image_features], action_dim=ACTION_DIM)

    def add_geco(demo: Demo) -> None:
        observations: dict[str, np.ndarray | str] = {
            STATE_KEY: demo.states[:, :state_dim],
            "prompt": PROMPTS[demo.task],
        }
        observations |= {image_key(c): f for c, f in _held(demo, every).items()}
        writer.add_episode(observations, demo.actions)

    return add_geco, lambda output, info: writer.save(output, info=info)
