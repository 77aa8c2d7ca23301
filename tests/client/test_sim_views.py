"""``geco_client.sim.views``: the observation a served model reads, built from its metadata."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from geco_client.sim.envs import PROMPT_KEY, STATE_KEY, observation
from geco_client.sim.views import Views

STATE = {"key": STATE_KEY, "kind": "state", "dtype": "float32", "shape": [39]}
PROMPT = {"key": PROMPT_KEY, "kind": "prompt", "dtype": "string", "shape": []}
CAMERA = {"key": "observation/images/corner3", "kind": "image", "dtype": "uint8",
          "shape": [64, 64, 3]}  # fmt: skip


class Tagged(Views):
    """Frames that say which env, camera and size they were rendered for."""

    def frame(self, env: Any, camera: str, size: int) -> np.ndarray:
        return np.full((size, size, 3), env["tag"], np.uint8)


def test_a_state_model_needs_nothing_added() -> None:
    views = Views.of_spec([STATE, PROMPT])
    assert views == Views() and not views.renders
    assert views.completer(object()) is None


def test_a_camera_model_gets_its_state_prefix_and_a_frame_when_sent() -> None:
    views = Tagged.of_spec([{**STATE, "shape": [4]}, CAMERA, PROMPT])
    assert views.state_dim == 4
    assert views.cameras == (("observation/images/corner3", "corner3", 64),)
    state = np.arange(39, dtype=np.float32)
    complete = views.completer({"tag": 7})
    assert complete is not None
    obs = complete(observation(state, "reach-v3"))
    np.testing.assert_array_equal(obs[STATE_KEY], state[:4])
    assert obs[STATE_KEY].flags.c_contiguous
    assert obs[CAMERA["key"]].shape == (64, 64, 3) and int(obs[CAMERA["key"]][0, 0, 0]) == 7
    assert obs[PROMPT_KEY] == "reach the goal position"


@pytest.mark.parametrize(
    ("feature", "named"),
    [
        ({**STATE, "shape": [7]}, "width 39 or 4"),
        ({**STATE, "key": "observation/joints"}, "'observation/joints'"),
        ({**CAMERA, "shape": [64, 48, 3]}, "square RGB frames"),
        ({**CAMERA, "shape": [64, 64, 1]}, "square RGB frames"),
        ({**CAMERA, "key": "observation/image"}, "does not name a camera"),
    ],
)
def test_a_spec_meta_world_cannot_fill_is_refused_by_name(
    feature: dict[str, Any], named: str
) -> None:
    with pytest.raises(ValueError, match=named):
        Views.of_spec([feature, PROMPT])
