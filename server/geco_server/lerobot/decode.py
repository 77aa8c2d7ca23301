"""LeRobot's two requests read from their pickles into typed, checked messages.

``read_policy_setup`` and ``read_observation`` decode with the allow-list unpickler and then
check every field's type, range and count; a failure is :class:`RefusedPickle` naming the
field. What the model needs of them (names, shapes, dtypes) is checked by ``features.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from geco_server.lerobot.messages import InertObservation, InertPolicyConfig
from geco_server.lerobot.unpickler import RefusedPickle, load, unwrap

MAX_FEATURES = 64
MAX_NAMES = 1024
MAX_KEYS = 1024  # entries of one raw observation
MAX_TEXT = 1024  # characters of a name, a path or the task
MAX_TIMESTEP = 2**53


@dataclass(frozen=True)
class Feature:
    """One of the robot's ``lerobot_features``: ``observation.state`` or a camera."""

    dtype: str
    shape: tuple[int, ...]
    names: tuple[str, ...] | None


@dataclass(frozen=True)
class PolicySetup:
    helpers: str  # the LeRobot module the client's classes live in (its release line)
    policy_type: str
    model: str  # pretrained_name_or_path: a repository model or an operator alias
    features: dict[str, Feature]
    actions_per_chunk: int
    device: str
    rename_map: dict[str, str]


@dataclass(frozen=True)
class RobotObservation:
    timestamp: float
    timestep: int
    must_go: bool
    values: dict[str, Any]  # key -> float, numpy array or str (the task)


def _text(value: Any, what: str, empty: bool = False) -> str:
    if not isinstance(value, str) or len(value) > MAX_TEXT or (not value and not empty):
        raise RefusedPickle("type", f"{what} must be a string of 1 to {MAX_TEXT} characters")
    return value


def _int(value: Any, what: str, low: int, high: int) -> int:
    if isinstance(value, np.integer):
        value = int(value)
    if type(value) is not int or not low <= value <= high:
        raise RefusedPickle("type", f"{what} must be an integer in [{low}, {high}]")
    return value


def _feature(key: str, raw: Any) -> Feature:
    if not isinstance(raw, dict):
        raise RefusedPickle("type", f"lerobot_features[{key!r}] must be a dict", key=key)
    dtype = _text(raw.get("dtype"), f"lerobot_features[{key!r}]['dtype']")
    shape = raw.get("shape")
    if not isinstance(shape, tuple | list) or not 1 <= len(shape) <= 3:
        raise RefusedPickle("type", f"lerobot_features[{key!r}]['shape'] must be 1 to 3 sizes")
    dims = tuple(_int(n, f"lerobot_features[{key!r}]['shape']", 1, 2**16) for n in shape)
    names = raw.get("names")
    if names is not None:
        if not isinstance(names, list | tuple) or len(names) > MAX_NAMES:
            raise RefusedPickle("type", f"lerobot_features[{key!r}]['names'] must be a list")
        names = tuple(_text(n, f"a name of lerobot_features[{key!r}]") for n in names)
    return Feature(dtype, dims, names)


def read_policy_setup(data: bytes) -> PolicySetup:
    """``PolicySetup.data``: a pickled ``RemotePolicyConfig``."""
    obj, helpers = load(data, InertPolicyConfig)
    f = obj.fields
    features = f["lerobot_features"]
    if not isinstance(features, dict) or not 1 <= len(features) <= MAX_FEATURES:
        raise RefusedPickle("type", f"lerobot_features must be a dict of 1 to {MAX_FEATURES}")
    rename = f.get("rename_map") or {}
    if not isinstance(rename, dict) or len(rename) > MAX_FEATURES:
        raise RefusedPickle("type", "rename_map must be a dict of feature keys")
    return PolicySetup(
        helpers=helpers,
        policy_type=_text(f["policy_type"], "policy_type"),
        model=_text(f["pretrained_name_or_path"], "pretrained_name_or_path"),
        features={_text(k, "a lerobot_features key"): _feature(k, v) for k, v in features.items()},
        actions_per_chunk=_int(f["actions_per_chunk"], "actions_per_chunk", 1, 2**20),
        device=_text(f.get("device", "cpu"), "device", empty=True),
        rename_map={
            _text(k, "a rename_map key"): _text(v, "a rename_map value") for k, v in rename.items()
        },
    )


def _value(key: str, raw: Any) -> Any:
    if type(raw) is float:  # a motor's position: most of an observation's entries
        if not math.isfinite(raw):
            raise RefusedPickle("type", f"observation[{key!r}] is not finite", key=key)
        return raw
    value = unwrap(raw)
    if isinstance(value, str):
        return _text(value, f"observation[{key!r}]", empty=True)
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, bool | int | float | np.bool_ | np.integer | np.floating):
        number = float(value)
        if not math.isfinite(number):
            raise RefusedPickle("type", f"observation[{key!r}] is not finite", key=key)
        return number
    raise RefusedPickle(
        "type", f"observation[{key!r}] must be a number, a numpy array or text", key=key
    )


def read_observation(data: bytes) -> RobotObservation:
    """The reassembled ``Observation`` pieces: a pickled ``TimedObservation``."""
    obj, _ = load(data, InertObservation)
    f = obj.fields
    values = f["observation"]
    if not isinstance(values, dict) or len(values) > MAX_KEYS:
        raise RefusedPickle("type", f"the observation must be a dict of at most {MAX_KEYS} keys")
    timestamp = unwrap(f["timestamp"])
    if not isinstance(timestamp, int | float | np.floating) or not math.isfinite(timestamp):
        raise RefusedPickle("type", "timestamp must be a finite number")
    must_go = f.get("must_go", False)
    if not isinstance(must_go, bool | np.bool_):
        raise RefusedPickle("type", "must_go must be a bool")
    return RobotObservation(
        timestamp=float(timestamp),
        timestep=_int(f["timestep"], "timestep", 0, MAX_TIMESTEP),
        must_go=bool(must_go),
        values={_text(k, "an observation key"): _value(k, v) for k, v in values.items()},
    )
