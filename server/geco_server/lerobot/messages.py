"""LeRobot's message classes as inert types of our own, and the typed messages read off them.

The allow-list unpickler (``unpickler.py``) maps ``RemotePolicyConfig`` and ``TimedObservation``
of both LeRobot layouts (``lerobot.async_inference.helpers``, 0.4.x; ``lerobot.scripts.server.
helpers``, 0.3.x) onto :class:`InertPolicyConfig` and :class:`InertObservation`: plain holders
whose ``__setstate__`` takes a dict of the known field names and nothing else. They run no
code of the sender's choosing: no ``__init__`` arguments, no ``__reduce__``, no properties.
"""

from __future__ import annotations

from typing import Any, ClassVar

#: The modules LeRobot's message classes live in, by LeRobot release line.
HELPERS_MODULES = {
    "lerobot.async_inference.helpers": "0.4",
    "lerobot.scripts.server.helpers": "0.3",
}


class Inert:
    """A pickled dataclass instance's fields, held as given (checked later, by the reader)."""

    FIELDS: ClassVar[frozenset[str]] = frozenset()
    REQUIRED: ClassVar[frozenset[str]] = frozenset()

    def __init__(self) -> None:
        self.fields: dict[str, Any] = {}

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
            raise TypeError(f"{type(self).__name__}: the pickled state is not a field dict")
        unknown = set(state) - self.FIELDS
        if unknown:
            raise TypeError(f"{type(self).__name__}: unknown fields {sorted(unknown)}")
        self.fields = dict(state)

    def missing(self) -> list[str]:
        return sorted(self.REQUIRED - set(getattr(self, "fields", {})))


class InertPolicyConfig(Inert):
    """LeRobot's ``RemotePolicyConfig`` (``rename_map`` from 0.4 on)."""

    FIELDS = frozenset(
        {
            "policy_type",
            "pretrained_name_or_path",
            "lerobot_features",
            "actions_per_chunk",
            "device",
            "rename_map",
        }
    )
    REQUIRED = frozenset(
        {"policy_type", "pretrained_name_or_path", "lerobot_features", "actions_per_chunk"}
    )


class InertObservation(Inert):
    """LeRobot's ``TimedObservation``."""

    FIELDS = frozenset({"timestamp", "timestep", "observation", "must_go"})
    REQUIRED = frozenset({"timestamp", "timestep", "observation"})


#: The classes a pickle may name, per helpers module.
MESSAGE_CLASSES: dict[str, type[Inert]] = {
    "RemotePolicyConfig": InertPolicyConfig,
    "TimedObservation": InertObservation,
}
