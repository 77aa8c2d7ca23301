"""A robot's session: LeRobot's observation filter, the chunk's timesteps, the warm start."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from geco_server.lerobot.decode import PolicySetup, RobotObservation
from geco_server.lerobot.features import FeatureMap
from geco_server.lerobot.sessions import FPS, Planned, Session, SessionTable, Setup

pytestmark = pytest.mark.timeout(30)

HORIZON, SENT = 16, 8


def session(atol: float = 1.0) -> Session:
    s = Session("ipv4:127.0.0.1:1", atol)
    policy = PolicySetup("lerobot.async_inference.helpers", "act", "m", {}, SENT, "cpu", {})
    s.setup = Setup(policy, "m", FeatureMap(None, (), (), None, None), SENT, HORIZON)
    return s


def obs(timestep: int, must_go: bool = False, stamp: float = 100.0) -> RobotObservation:
    return RobotObservation(stamp, timestep, must_go, {})


def offer(s: Session, timestep: int, state: float = 0.0, must_go: bool = False) -> bool:
    return s.offer(obs(timestep, must_go), np.full(3, state, np.float32), {})


def take(s: Session) -> Planned | None:
    return asyncio.run(s.take(0.0))


def plan_chunk(s: Session, planned: Planned) -> tuple[list[int], list[float]]:
    chunk = np.arange(HORIZON * 2, dtype=np.float32).reshape(HORIZON, 2) + 100 * planned.first_label
    rows, labels, stamps = s.planned(planned, chunk)
    assert len(rows) == SENT
    return labels, stamps


def test_the_first_observation_always_goes_in_then_lerobots_filter_applies() -> None:
    s = session(atol=1.0)
    assert offer(s, 0, 0.0)
    assert take(s) is not None
    assert not offer(s, 0, 5.0), "a timestep already planned from is dropped"
    assert not offer(s, 3, 0.5), "a state within atol of the last planned-from one is dropped"
    assert offer(s, 3, 2.0), "a state that moved by atol or more goes in"
    assert offer(s, 3, 0.0, must_go=True), "must_go always goes in"


def test_atol_zero_keeps_only_the_timestep_check() -> None:
    s = session(atol=0.0)
    offer(s, 0)
    take(s)
    assert not offer(s, 0, 0.0)
    assert offer(s, 1, 0.0), "an identical state of a new timestep goes in"


def test_the_slot_holds_the_latest_observation() -> None:
    s = session()
    offer(s, 0, must_go=True)
    offer(s, 5, must_go=True)
    planned = take(s)
    assert planned is not None and planned.obs.timestep == 5
    assert take(s) is None


def test_timesteps_and_timestamps_follow_the_executed_action() -> None:
    s = session()
    offer(s, 0, must_go=True)
    first = take(s)
    assert first is not None and first.first_label == 0 and first.prev_actions is None
    labels, stamps = plan_chunk(s, first)
    assert labels == list(range(8)), "nothing executed yet: the chunk starts at step 0"
    assert stamps == [100.0 + i / FPS for i in range(8)]
    # The robot executed steps 0..7: its observation carries timestep 7.
    offer(s, 7, must_go=True)
    second = take(s)
    assert second is not None and second.first_label == 8
    labels, stamps = plan_chunk(s, second)
    assert labels == list(range(8, 16)), "row 0 is the action after the observation"
    assert stamps[0] == pytest.approx(100.0 + 1 / FPS)


def test_a_replan_is_warm_started_from_the_unexecuted_rest() -> None:
    s = session()
    offer(s, 0, must_go=True)
    first = take(s)
    assert first is not None
    plan_chunk(s, first)  # rows labelled 0..15 planned, 0..7 sent
    offer(s, 5, must_go=True)  # executed 0..5
    replan = take(s)
    assert replan is not None and replan.prev_actions is not None
    chunk = np.arange(HORIZON * 2, dtype=np.float32).reshape(HORIZON, 2)
    assert np.array_equal(replan.prev_actions, chunk[6:]), "labels 6..15, as the broker sends"


def test_ready_replaces_only_the_callers_session() -> None:
    table = SessionTable(atol=1.0)
    a, b = table.ready("peer-a"), table.ready("peer-b")
    offer(a, 0, must_go=True)
    fresh_b = table.ready("peer-b")
    assert fresh_b is not b and table.get("peer-a") is a
    assert take(a) is not None, "a's observation survived b's Ready"


def test_the_table_is_bounded() -> None:
    table = SessionTable(atol=1.0, capacity=2)
    for peer in ("a", "b", "c"):
        table.ready(peer)
    assert len(table) == 2 and table.get("a") is None


def test_a_robot_that_ran_out_is_planned_whatever_its_must_go_flag() -> None:
    """The stock client can clear must_go after the reply that set it (its threads race when
    the answer is fast); its next observations, all of an empty queue, must not be dropped."""
    s = session(atol=1.0)
    offer(s, 0, must_go=True)
    first = take(s)
    assert first is not None
    plan_chunk(s, first)  # labels 0..7 sent
    assert not offer(s, 4, 0.0), "actions left: LeRobot's filter applies"
    assert offer(s, 7, 0.0), "the last action sent was executed: planned although similar"
    assert take(s) is not None
    assert not offer(s, 7, 0.0), "once per timestep"
