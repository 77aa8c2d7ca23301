"""Meta-World v3 tasks with fresh layouts, their instructions, experts and seed ranges.

Meta-World freezes each env's object/goal layout to one of 50 pre-sampled variations
(``_freeze_rand_vec``). Here every episode draws its own: ``TaskEnv.reset(seed)`` reseeds the
env's generator and samples the layout from it, so an episode's initial state is a pure function
of its layout seed. Demonstrations draw seeds from ``[0, EVAL_SEED_BASE)`` and evaluations from
``[EVAL_SEED_BASE, ∞)``, so no evaluation layout was ever demonstrated.

Observations are the 39-D goal-observable state (hand, gripper, two objects, previous frame,
goal); actions are 4-D in [−1, 1] (end-effector delta xyz, gripper effort). This module has no
torch: the robot loop (``geco-robot``) and the method library (``geco.sim``) share it.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
STATE_DIM, ACTION_DIM = 39, 4
#: Hand xyz + gripper opening: the proprioceptive prefix of the 39-D state (objects 4–17,
#: the previous frame 18–35, goal 36–38 follow).
PROPRIO_DIM = 4
EVAL_SEED_BASE = 1_000_000  # layout seeds below this are for demonstrations only

#: The MT10 tasks, with the instruction each one is given as its ``prompt``.
MT10: dict[str, str] = {
    "reach-v3": "reach the goal position",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "door-open-v3": "open the door",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "button-press-topdown-v3": "press the button down from above",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}

#: Held-out tasks for the OOD experiment: outside MT10, each with an object or a goal motion MT10
#: never demonstrates (a pilot MT10 policy solved door-close, coffee-push and plate-slide on its
#: null prompt: near-distribution tasks, so they are not used; see benchmarks/metaworld/README).
HELD_OUT: dict[str, str] = {
    "button-press-v3": "press the button from the side",
    "faucet-open-v3": "turn the faucet on",
    "handle-pull-v3": "pull the handle up",
    "dial-turn-v3": "turn the dial",
    "hammer-v3": "hammer the nail in",
}

PROMPTS: dict[str, str] = {**MT10, **HELD_OUT}
TASK_SETS: dict[str, tuple[str, ...]] = {"mt10": tuple(MT10), "held-out": tuple(HELD_OUT)}
#: The camera of rendered rollouts (Meta-World's cameras: topview, corner … corner4, …).
CAMERA = "corner"


class SimulatorUnavailable(RuntimeError):
    """The optional simulator (``metaworld``) is not installed."""


def _metaworld() -> Any:
    try:
        import metaworld.env_dict
        import metaworld.policies
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise SimulatorUnavailable(
            "Meta-World is not installed; install the extra: pip install 'geco-client[sim]'"
        ) from exc
    return metaworld


def resolve_tasks(spec: str | Sequence[str]) -> tuple[str, ...]:
    """Task names from a set name (``mt10``, ``held-out``) or a comma list (``-v3`` optional)."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    tasks: list[str] = []
    for item in (i.strip() for i in items if i.strip()):
        if item in TASK_SETS:
            tasks += TASK_SETS[item]
            continue
        name = item if item.endswith("-v3") else f"{item}-v3"
        if name not in PROMPTS:
            known = ", ".join([*TASK_SETS, *PROMPTS])
            raise ValueError(f"unknown task {item!r}; choose from: {known}")
        tasks.append(name)
    if not tasks:
        raise ValueError("no tasks given")
    return tuple(dict.fromkeys(tasks))


def observation(state: np.ndarray, task: str) -> dict[str, Any]:
    """The policy's observation dict for a raw 39-D env state."""
    return {STATE_KEY: np.asarray(state, dtype=np.float32), PROMPT_KEY: PROMPTS[task]}


class TaskEnv:
    """One Meta-World task env whose layout is drawn afresh from each reset's seed."""

    def __init__(self, task: str) -> None:
        mw = _metaworld()
        if task not in PROMPTS:
            raise ValueError(f"unknown task {task!r}")
        self.task = task
        self.env = mw.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"](
            seed=0
        )
        self.env._freeze_rand_vec = False  # fresh layouts ...
        self.env.seeded_rand_vec = True  # ... drawn from env.np_random, which reset() seeds
        self.max_path_length = int(self.env.max_path_length)
        self._renderer: Any = None

    def reset(self, seed: int) -> np.ndarray:
        self.env.seed(int(seed))
        state, _ = self.env.reset()
        return state

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """One control step; returns the next state and the success flag."""
        clipped = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        state, _, _, _, info = self.env.step(clipped)
        return state, bool(info["success"])

    def layout(self) -> np.ndarray:
        """The sampled layout vector (object and goal positions) of the current episode."""
        return np.array(self.env._last_rand_vec, dtype=np.float64)

    def render(self, width: int = 320, height: int = 240, camera: str = CAMERA) -> np.ndarray:
        """An offscreen RGB frame ``[height, width, 3]`` uint8 of the current state.

        MuJoCo picks its GL backend from ``MUJOCO_GL`` (``egl`` or ``osmesa`` for offscreen)
        when it is first imported: set it before building the first env."""
        import mujoco

        if self._renderer is None or (self._renderer.height, self._renderer.width) != (
            height,
            width,
        ):
            self.close_renderer()
            self._renderer = mujoco.Renderer(self.env.model, height, width)
        self._renderer.update_scene(self.env.data, camera=camera)
        return np.array(self._renderer.render(), dtype=np.uint8)

    def close_renderer(self) -> None:
        renderer, self._renderer = self._renderer, None
        if renderer is not None:
            renderer.close()

    def close(self) -> None:
        from geco_client.sim.camera import release

        self.close_renderer()
        release(self)  # the policy camera's renderer (geco_client.sim.camera.render)
        self.env.close()


def expert(task: str) -> Any:
    """Meta-World's scripted expert for ``task``: ``get_action(state) -> [4]``."""
    return _metaworld().policies.ENV_POLICY_MAP[task]()


def quiet_experts() -> None:
    """The experts warn on every saturated action; keep the progress bar readable."""
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
