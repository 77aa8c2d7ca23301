"""Meta-World v3 tasks with fresh layouts, their instructions, experts and seed ranges.

The torch-free definitions live in the client (``geco_client.sim.envs``), which the robot loop
``geco-robot`` uses without the method library; this module re-exports them for ``geco.sim``
and adds what needs ``geco``: the checkpoint's observation features and errors that are
``GeCOError``s. See the client module for the layout seeds and the observation.
"""

from __future__ import annotations

from typing import Any

from geco.config import ObservationFeature
from geco.errors import GeCOError
from geco_client.sim import envs as _envs
from geco_client.sim.envs import (
    ACTION_DIM,
    EVAL_SEED_BASE,
    HELD_OUT,
    MT10,
    PROMPT_KEY,
    PROMPTS,
    PROPRIO_DIM,
    STATE_DIM,
    STATE_KEY,
    TASK_SETS,
    observation,
    quiet_experts,
    resolve_tasks,
)

__all__ = [
    "ACTION_DIM",
    "EVAL_SEED_BASE",
    "HELD_OUT",
    "MT10",
    "PROMPTS",
    "PROMPT_KEY",
    "PROPRIO_DIM",
    "STATE_DIM",
    "STATE_KEY",
    "TASK_SETS",
    "SimulatorUnavailable",
    "TaskEnv",
    "expert",
    "features",
    "observation",
    "quiet_experts",
    "resolve_tasks",
]

_HINT = "Meta-World is not installed; install the extra: pip install -e '.[metaworld]'"


class SimulatorUnavailable(GeCOError, _envs.SimulatorUnavailable):
    """The optional ``metaworld`` extra is not installed."""


def features(state_dim: int = STATE_DIM) -> list[ObservationFeature]:
    """The observation features of a Meta-World dataset and checkpoint (``state_dim`` 4:
    proprioception only)."""
    return [
        ObservationFeature(key=STATE_KEY, kind="state", dtype="float32", shape=(state_dim,)),
        ObservationFeature(key=PROMPT_KEY, kind="prompt", dtype="string", shape=()),
    ]


class TaskEnv(_envs.TaskEnv):
    """One Meta-World task env whose layout is drawn afresh from each reset's seed."""

    def __init__(self, task: str) -> None:
        try:
            super().__init__(task)
        except _envs.SimulatorUnavailable as exc:  # pragma: no cover - depends on the env
            raise SimulatorUnavailable(_HINT) from exc


def expert(task: str) -> Any:
    """Meta-World's scripted expert for ``task``: ``get_action(state) -> [4]``."""
    try:
        return _envs.expert(task)
    except _envs.SimulatorUnavailable as exc:  # pragma: no cover - depends on the env
        raise SimulatorUnavailable(_HINT) from exc
