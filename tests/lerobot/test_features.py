"""A robot's ``lerobot_features`` mapped onto a served model's spec, in process."""

from __future__ import annotations

import numpy as np
import pytest

from geco_server.lerobot.decode import Feature, PolicySetup, RobotObservation
from geco_server.lerobot.features import FeatureMap, feature_map, parse_action_order
from geco_server.runtime.errors import InvalidRequest
from geco_server.runtime.metadata import (
    FeatureSpec,
)

pytestmark = pytest.mark.timeout(30)

NAMES = ("a.pos", "b.pos")


SPEC = (
    FeatureSpec("observation/state", "state", "float32", (2,)),
    FeatureSpec("prompt", "prompt", "string", ()),
    FeatureSpec("observation/images/top", "image", "uint8", (8, 8, 3)),
)


def mapped(setup: PolicySetup, order: tuple[int, ...] | None = None) -> FeatureMap:
    return feature_map(setup, "cam", SPEC, order)


def setup(cameras: dict[str, tuple[int, ...]], rename: dict[str, str] | None = None) -> PolicySetup:
    features = {"observation.state": Feature("float32", (2,), NAMES)}
    features |= {f"observation.images.{k}": Feature("image", v, None) for k, v in cameras.items()}
    return PolicySetup("h", "act", "cam", features, 8, "cpu", rename or {})


def test_state_cameras_and_task_become_the_models_observation() -> None:
    renamed = {"observation.images.front": "observation.images.top"}
    mapping = mapped(setup({"front": (8, 8, 3)}, renamed))
    frame = np.zeros((8, 8, 3), np.uint8)
    obs = RobotObservation(
        0.0, 0, True, {"b.pos": 2.0, "a.pos": 1.0, "front": frame, "task": "close the drawer"}
    )
    state = mapping.state(obs)
    assert state.tolist() == [1.0, 2.0] and state.dtype == np.float32, "in feature order"
    out = mapping.observation(obs, state)
    assert set(out) == {"observation/state", "observation/images/top", "prompt"}
    assert out["prompt"] == "close the drawer" and out["observation/images/top"] is frame


def test_a_missing_motor_or_wrong_frame_is_named() -> None:
    mapping = mapped(setup({"top": (8, 8, 3)}))
    with pytest.raises(InvalidRequest, match=r"'b\.pos'"):
        mapping.state(RobotObservation(0.0, 0, True, {"a.pos": 1.0}))
    state = np.zeros(2, np.float32)
    bad = RobotObservation(0.0, 0, True, {"top": np.zeros((4, 4, 3), np.uint8), "task": "x"})
    with pytest.raises(InvalidRequest, match=r"sent \[4, 4, 3\]"):
        mapping.observation(bad, state)


def test_the_action_order_is_the_models_unless_the_operator_permutes_it() -> None:
    chunk = np.arange(6, dtype=np.float32).reshape(2, 3)
    assert np.array_equal(mapped(setup({"top": (8, 8, 3)})).actions(chunk), chunk)
    order = parse_action_order("2,0,1", 3)
    permuted = mapped(setup({"top": (8, 8, 3)}), order).actions(chunk)
    assert permuted[0].tolist() == [2.0, 0.0, 1.0]
    for text in ("0,1", "0,0,1", "a,b,c"):
        with pytest.raises(ValueError, match="--lerobot-action-order"):
            parse_action_order(text, 3)
