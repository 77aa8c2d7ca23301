"""The OOD benchmark's shifts (``geco.sim.shifts``) do what their names say, reproducibly."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")

from geco.sim.envs import HELD_OUT, MT10, PROMPT_KEY, PROMPTS, STATE_KEY, TaskEnv
from geco.sim.rollout import episode_specs
from geco.sim.shifts import MISMATCH, SCENE_TASK, SENSOR_DIMS, SENSOR_OFFSET, observe, reset

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("task", ["reach-v3", "peg-insert-side-v3", "door-open-v3"])
def test_layout_shift_leaves_the_ranges_and_the_next_episode_returns(task: str) -> None:
    env = TaskEnv(task)
    space = env.env._random_reset_space
    varying = space.high - space.low > 1e-9
    state = reset(env, 1_000_001, "layout")
    layout = env.layout()
    outside = (layout < space.low - 1e-9) | (layout > space.high + 1e-9)
    assert outside[varying].all()
    assert np.array_equal(reset(env, 1_000_001, "layout"), state)  # a function of the seed
    reset(env, 1_000_002, "none")
    inside = env.layout()
    assert ((inside >= space.low - 1e-9) & (inside <= space.high + 1e-9)).all()
    env.close()


def test_sensor_and_instruction_shifts_change_only_what_the_policy_sees() -> None:
    state = np.arange(39, dtype=np.float32)
    seen = observe(state, "push-v3", "sensor")[STATE_KEY]
    changed = np.flatnonzero(seen != state)
    assert set(changed) <= set(SENSOR_DIMS) and np.allclose(
        seen[list(SENSOR_DIMS)] - state[list(SENSOR_DIMS)], SENSOR_OFFSET, atol=1e-5
    )
    assert observe(state, "push-v3", "sensor")[PROMPT_KEY] == PROMPTS["push-v3"]
    wrong = observe(state, "push-v3", "instruction")
    assert wrong[PROMPT_KEY] == PROMPTS[MISMATCH["push-v3"]] != PROMPTS["push-v3"]
    assert np.array_equal(wrong[STATE_KEY], state)
    assert sorted(MISMATCH.values()) == sorted(MT10) and all(k != v for k, v in MISMATCH.items())


def test_scene_shift_sends_a_held_out_scene_under_an_mt10_instruction() -> None:
    state = np.arange(39, dtype=np.float32)
    seen = observe(state, "hammer-v3", "scene")
    assert seen[PROMPT_KEY] == PROMPTS[SCENE_TASK["hammer-v3"]] == MT10["pick-place-v3"]
    assert np.array_equal(seen[STATE_KEY], state)
    assert set(SCENE_TASK) == set(HELD_OUT) and set(SCENE_TASK.values()) <= set(MT10)
    with pytest.raises(ValueError, match="outside MT10"):
        episode_specs(("reach-v3",), 1, shift="scene")
    assert {s.shift for s in episode_specs(("dial-turn-v3",), 2, shift="scene")} == {"scene"}


def test_shift_kinds_are_checked_against_their_tasks() -> None:
    with pytest.raises(ValueError, match="runs MT10 tasks"):
        episode_specs(("hammer-v3",), 1, shift="layout")
    with pytest.raises(ValueError, match="outside MT10"):
        episode_specs(("reach-v3",), 1, shift="task")
    with pytest.raises(ValueError, match="unknown shift"):
        episode_specs(("reach-v3",), 1, shift="weather")
    with pytest.raises(ValueError, match="runs MT10 tasks"):
        episode_specs(("hammer-v3",), 1, shift="lighting")
    assert {s.shift for s in episode_specs(("reach-v3",), 2, shift="sensor")} == {"sensor"}
