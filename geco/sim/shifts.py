"""Distribution shifts of the OOD benchmark: how an episode's scene or observation departs from
what the MT10 policy was trained on.

- ``none``: an MT10 task, a fresh layout from the demonstrated ranges, its own instruction;
- ``task``: a held-out task (``HELD_OUT``) under its own, never-seen instruction;
- ``scene``: a held-out task's scene under a known MT10 instruction (``SCENE_TASK``: the MT10
  task nearest to it): the instruction is familiar, only the scene is new;
- ``layout``: an MT10 task under its known instruction, objects and goal placed *outside* the
  ranges its demonstrations were drawn from (every varying coordinate of Meta-World's layout
  vector pushed beyond its range by ``LAYOUT_MARGIN`` of the range's width, at least
  ``LAYOUT_MIN_OFFSET`` metres, on a side drawn per coordinate);
- ``sensor``: an MT10 task whose first object's position reads ``SENSOR_OFFSET`` metres off
  (a miscalibrated tracker: the current and the previous frame of the 39-D state), the scene
  itself unchanged;
- ``instruction``: an MT10 scene under another MT10 task's instruction (``MISMATCH``: each task
  gets the next one's);
- ``lighting``: an MT10 task whose scene is lit differently (every light and the headlight
  dimmed to ``LIGHT_SCALE``, a warm ambient tint ``LIGHT_TINT`` added): the state and the
  physics are unchanged, so only a camera policy can see it.

A shift is part of an episode's spec, so worker processes apply it the same way and an episode
stays a pure function of (task, layout seed, shift).
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np

from geco.sim.envs import MT10, PROMPT_KEY, PROMPTS, STATE_KEY, observation

SHIFTS = ("none", "task", "scene", "layout", "sensor", "instruction", "lighting")
#: The shift kinds that run the held-out tasks' scenes.
HELD_OUT_SHIFTS = ("task", "scene")
#: The shift kinds that run MT10 scenes (``task`` runs the held-out tasks).
MT10_SHIFTS = ("layout", "sensor", "instruction", "lighting")

LAYOUT_MARGIN = (0.25, 0.75)  # how far past the range, in units of its width (uniform)
LAYOUT_MIN_OFFSET = 0.03  # metres: a narrow range is still left by a visible distance
MIN_SEPARATION = 0.16  # metres in the plane (the resets' loops ask ≥ 0.15 and ≥ 0.1)
SENSOR_DIMS = (4, 5, 6, 22, 23, 24)  # object 1's position, current and previous frame
SENSOR_OFFSET = np.array([0.05, -0.05, 0.0, 0.05, -0.05, 0.0], dtype=np.float32)

LIGHT_SCALE = 0.5  # of every light's and the headlight's diffuse (and the headlight's ambient)
LIGHT_TINT = np.array([0.15, 0.08, 0.0])  # added to the headlight's ambient: a warm cast
#: env → its model's own (light diffuse, headlight diffuse, headlight ambient), once shifted.
_LIGHTS: weakref.WeakKeyDictionary[Any, tuple[np.ndarray, ...]] = weakref.WeakKeyDictionary()

#: ``scene``: the MT10 task whose instruction each held-out scene is sent with (the nearest).
SCENE_TASK: dict[str, str] = {
    "button-press-v3": "button-press-topdown-v3",
    "faucet-open-v3": "window-open-v3",
    "handle-pull-v3": "drawer-open-v3",
    "dial-turn-v3": "reach-v3",
    "hammer-v3": "pick-place-v3",
}

_TASKS = list(MT10)
MISMATCH: dict[str, str] = {t: _TASKS[(i + 1) % len(_TASKS)] for i, t in enumerate(_TASKS)}


def check_shift(shift: str, task: str) -> None:
    if shift not in SHIFTS:
        raise ValueError(f"unknown shift {shift!r}; choose from {', '.join(SHIFTS)}")
    if shift in MT10_SHIFTS and task not in MT10:
        raise ValueError(f"shift {shift!r} runs MT10 tasks, got {task!r}")
    if shift in HELD_OUT_SHIFTS and task in MT10:
        raise ValueError(f"shift {shift!r} runs tasks outside MT10, got {task!r}")
    if shift == "scene" and task not in SCENE_TASK:
        raise ValueError(f"shift 'scene' has no MT10 instruction for {task!r}")


def outside_layout(low: np.ndarray, high: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A layout vector with every varying coordinate outside ``[low, high]``, whose object and
    goal (the first two 3-vectors) lie ``MIN_SEPARATION`` apart in the plane: Meta-World's
    resets redraw until they do, which a fixed vector would turn into an endless loop."""
    for _ in range(1000):
        vec = _outside(low, high, rng)
        if vec.size < 6 or np.linalg.norm(vec[:2] - vec[3:5]) >= MIN_SEPARATION:
            return vec
    raise ValueError("no outside layout with separated object and goal")  # pragma: no cover


def _outside(low: np.ndarray, high: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    vec = rng.uniform(low, high)
    width = high - low
    varying = width > 1e-9
    side = rng.choice([-1.0, 1.0], size=low.shape)
    offset = np.maximum(rng.uniform(*LAYOUT_MARGIN, size=low.shape) * width, LAYOUT_MIN_OFFSET)
    edge = np.where(side > 0, high, low)
    return np.where(varying, edge + side * offset, vec)


def set_lighting(env: Any, shifted: bool) -> None:
    """The ``lighting`` shift on ``env``'s model, or (``shifted`` False) its own lights back."""
    if not shifted and env not in _LIGHTS:
        return  # never shifted: nothing to restore
    model = env.env.model
    head = model.vis.headlight
    saved = _LIGHTS.setdefault(
        env, (model.light_diffuse.copy(), head.diffuse.copy(), head.ambient.copy())
    )
    scale = LIGHT_SCALE if shifted else 1.0
    model.light_diffuse[:] = saved[0] * scale
    head.diffuse[:] = saved[1] * scale
    head.ambient[:] = saved[2] * scale + (LIGHT_TINT if shifted else 0.0)


def reset(env: Any, seed: int, shift: str) -> np.ndarray:
    """``env.reset(seed)``, with the layout moved outside the demonstrated ranges for the
    ``layout`` shift (drawn from the same seed, so the episode is reproducible) and the
    scene's lights changed for ``lighting`` (a reused env gets its own lights back)."""
    set_lighting(env, shift == "lighting")
    if shift != "layout":
        return np.asarray(env.reset(seed))
    inner = env.env
    space = inner._random_reset_space
    vec = outside_layout(space.low, space.high, np.random.default_rng(seed))
    inner._last_rand_vec = vec
    inner._freeze_rand_vec = True  # reset() takes the vector set here ...
    try:
        return np.asarray(env.reset(seed))
    finally:
        inner._freeze_rand_vec = False  # ... and the next episode draws its own again


def observe(state: np.ndarray, task: str, shift: str) -> dict[str, Any]:
    """The observation the policy receives for the true env state under ``shift``."""
    obs = observation(state, task)
    if shift == "sensor":
        seen = np.array(obs[STATE_KEY], dtype=np.float32)
        seen[list(SENSOR_DIMS)] += SENSOR_OFFSET
        obs[STATE_KEY] = seen
    elif shift == "instruction":
        obs[PROMPT_KEY] = PROMPTS[MISMATCH[task]]
    elif shift == "scene":
        obs[PROMPT_KEY] = PROMPTS[SCENE_TASK[task]]
    return obs
