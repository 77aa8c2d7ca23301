"""LeRobot's message dataclasses, field for field, under their real module names, so the main
environment (which has no lerobot) can write the pickles a stock ``RobotClient`` writes.

Only the pickle matters here: ``pickle.dumps`` of these writes the same opcodes and names as
LeRobot's own classes (``tests/lerobot/test_robot_client.py`` drives the real client too).
:func:`installed` puts the modules in ``sys.modules`` for the duration of a ``with``.
"""

from __future__ import annotations

import contextlib
import sys
import types
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

MODULES = ("lerobot.async_inference.helpers", "lerobot.scripts.server.helpers")


def _classes(module: str) -> types.ModuleType:
    mod = types.ModuleType(module)

    @dataclass
    class TimedObservation:
        timestamp: float
        timestep: int
        observation: dict[str, Any]
        must_go: bool = False

    @dataclass
    class RemotePolicyConfig:
        policy_type: str
        pretrained_name_or_path: str
        lerobot_features: dict[str, Any]
        actions_per_chunk: int
        device: str = "cpu"
        rename_map: dict[str, str] = field(default_factory=dict)

    @dataclass
    class TimedAction:
        timestamp: float
        timestep: int
        action: Any

    for cls in (TimedObservation, RemotePolicyConfig, TimedAction):
        cls.__module__, cls.__qualname__ = module, cls.__name__
        setattr(mod, cls.__name__, cls)
    return mod


def _parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


@contextlib.contextmanager
def installed() -> Iterator[dict[str, types.ModuleType]]:
    """Both LeRobot layouts' helpers modules, importable while the block runs."""
    modules = {name: _classes(name) for name in MODULES}
    parents = {p: types.ModuleType(p) for m in MODULES for p in _parents(m) if p not in sys.modules}
    saved = {name: sys.modules.get(name) for name in [*MODULES, *parents]}
    sys.modules.update(parents)
    sys.modules.update(modules)
    try:
        yield modules
    finally:
        for name, previous in saved.items():
            if previous is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = previous
