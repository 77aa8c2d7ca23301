"""One session per robot: its setup, its latest observation, and what it was sent.

A stock ``RobotClient`` opens one gRPC channel and sends no identity of its own, so a session
is keyed by the gRPC peer (``ipv4:host:port``: one TCP connection). ``Ready`` replaces only
the caller's session. Robots in one process share a connection when their channels have the
same target and options (gRPC's global subchannel pool), and so share a session: run one
robot per process, as LeRobot's client does.

LeRobot's scheduling kept, per session (its server keeps them globally):

- the observation slot holds one observation; a newer one replaces it;
- ``must_go`` observations always go in. Others are dropped when their timestep was already
  planned from, or when their state is within ``atol`` (L2, robot units; LeRobot's 1.0) of
  the last planned-from state. ``atol`` 0 keeps only the timestep check.
- An observation whose timestep reaches the last action sent (the robot has run out: its
  queue is empty, LeRobot's own condition for ``must_go``) goes in as if it were ``must_go``,
  once per timestep. The stock client can clear its ``must_go`` flag just after the reply
  that set it arrives (two of its threads race when the answer is fast), and without this it
  would then wait forever on observations the filter drops.

Timesteps: an observation's timestep T is the last action the robot executed (0 before any).
Chunk row i is the action for step T + 1 + i, the first one the robot executes after the
observation, so it is labelled T + 1 + i; the session's first chunk (nothing executed yet,
T = 0) is labelled from 0. The client drops labels it has already executed and blends the rest
with its queue. Timestamps are the observation's plus ``(label − T) / fps``.

Warm start: the session keeps the whole planned chunk (the horizon, not only the rows sent);
a replan from timestep T sends its unexecuted rest — labels after T — as ``prev_actions``, as
``ActionChunkBroker(warm_start=True)`` does.
"""

from __future__ import annotations

import asyncio
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from geco_server.lerobot.decode import PolicySetup, RobotObservation
from geco_server.lerobot.features import FeatureMap

#: LeRobot's default control rate: the spacing of the reply's timestamps.
FPS = 30.0
#: Timesteps remembered as planned from (LeRobot keeps every one; this bounds the set).
MAX_PREDICTED = 4096


@dataclass
class Setup:
    """What ``SendPolicyInstructions`` settled: the model and how the robot maps onto it."""

    policy: PolicySetup
    model: str
    features: FeatureMap
    actions_per_chunk: int
    horizon: int


@dataclass
class Planned:
    """An observation taken for planning: its request pieces and the warm start it gets."""

    obs: RobotObservation
    observation: dict[str, object]
    prev_actions: np.ndarray | None
    first_label: int


@dataclass
class Session:
    peer: str
    atol: float
    setup: Setup | None = None
    _slot: tuple[RobotObservation, np.ndarray, dict[str, object]] | None = None
    _arrived: asyncio.Event = field(default_factory=asyncio.Event)
    _predicted: OrderedDict[int, None] = field(default_factory=OrderedDict)
    _last_state: np.ndarray | None = None
    _plan: np.ndarray | None = None  # the last chunk, [horizon, D], robot units
    _plan_start: int = 0  # the label of its row 0
    _delivered: bool = False
    _last_sent: int | None = None  # the label of the last row sent
    last_used: float = field(default_factory=time.monotonic)

    def offer(
        self, obs: RobotObservation, state: np.ndarray, observation: dict[str, object]
    ) -> bool:
        """Put ``obs`` in the slot unless LeRobot's filter drops it; whether it went in."""
        if not self._admits(obs, state):
            return False
        self._slot = (obs, state, observation)
        self._arrived.set()
        return True

    def _admits(self, obs: RobotObservation, state: np.ndarray) -> bool:
        if obs.must_go or self._last_state is None:
            return True
        if obs.timestep in self._predicted:
            return False
        if self._last_sent is not None and obs.timestep >= self._last_sent:
            return True  # the robot ran out of actions: must go, whatever its flag says
        return not (self.atol > 0 and float(np.linalg.norm(state - self._last_state)) < self.atol)

    async def take(self, timeout_s: float) -> Planned | None:
        """The slot's observation once there is one (None after ``timeout_s``), with its
        labels and warm start."""
        deadline = time.monotonic() + timeout_s
        while self._slot is None:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._arrived.clear()
            try:
                await asyncio.wait_for(self._arrived.wait(), left)
            except TimeoutError:
                return None
        obs, state, observation = self._slot
        self._slot = None
        self._predicted[obs.timestep] = None
        while len(self._predicted) > MAX_PREDICTED:
            self._predicted.popitem(last=False)
        self._last_state = state
        first = obs.timestep + 1 if self._delivered else obs.timestep
        return Planned(obs, observation, self._rest_after(obs.timestep), first)

    def _rest_after(self, timestep: int) -> np.ndarray | None:
        """The planned actions labelled after ``timestep``: those not executed yet."""
        if self._plan is None:
            return None
        index = timestep + 1 - self._plan_start
        if not 0 <= index < len(self._plan):
            return None
        return np.ascontiguousarray(self._plan[index:], dtype=np.float32)

    def planned(
        self, plan: Planned, actions: np.ndarray
    ) -> tuple[np.ndarray, list[int], list[float]]:
        """Record the chunk planned for ``plan``; the rows to send, their labels and stamps."""
        assert self.setup is not None
        self._plan, self._plan_start, self._delivered = actions, plan.first_label, True
        rows = actions[: self.setup.actions_per_chunk]
        labels = [plan.first_label + i for i in range(len(rows))]
        self._last_sent = labels[-1] if labels else self._last_sent
        t, stamp = plan.obs.timestep, plan.obs.timestamp
        return rows, labels, [stamp + (label - t) / FPS for label in labels]


class SessionTable:
    """Sessions by peer, the least recently used dropped beyond ``capacity``."""

    def __init__(self, atol: float, capacity: int = 1024) -> None:
        self.atol = atol
        self.capacity = capacity
        self._sessions: OrderedDict[str, Session] = OrderedDict()

    def __len__(self) -> int:
        return len(self._sessions)

    def ready(self, peer: str) -> Session:
        """A fresh session for ``peer`` (its previous one, if any, is gone)."""
        self._sessions.pop(peer, None)
        session = self._sessions[peer] = Session(peer, self.atol)
        while len(self._sessions) > self.capacity:
            self._sessions.popitem(last=False)
        return session

    def get(self, peer: str) -> Session | None:
        session = self._sessions.get(peer)
        if session is not None:
            self._sessions.move_to_end(peer)
            session.last_used = time.monotonic()
        return session
