"""``ActionChunkBroker``'s warm-start and real-time modes: which steps replan, with what.

The policy behind the broker is a scripted chunk source that keeps the warm-start contract
(its reply's first ``inference_delay`` actions are ``prev_actions[:d]``) and answers a call
only when the test says so, so a test decides exactly how many control steps a call takes.
The broker itself is the real one; ``tests/client/test_robot.py`` drives it against a server.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest
from waiting import wait_for

from geco_client import ActionChunkBroker, BasePolicy

HORIZON, DIM, STEPS_PER_CALL = 16, 2, 8


class ScriptedChunks(BasePolicy):
    """Call j answers actions ``100 * j + i`` at index i (both dims), after ``release(j)``."""

    def __init__(self, held: bool = False) -> None:
        self.requests: list[dict[str, Any]] = []
        self.held = held
        self._gates: dict[int, threading.Event] = {}
        self._lock = threading.Lock()

    def get_server_metadata(self) -> dict[str, Any]:
        return {"action_spec": {"horizon": HORIZON, "dim": DIM, "steps_per_call": STEPS_PER_CALL}}

    def gate(self, call: int) -> threading.Event:
        with self._lock:
            return self._gates.setdefault(call, threading.Event())

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            call = len(self.requests)
            self.requests.append(obs)
        if self.held and call > 0 and not self.gate(call).wait(timeout=30):
            raise TimeoutError(f"call {call} was never released")
        actions = np.repeat((100.0 * call + np.arange(HORIZON))[:, None], DIM, 1)
        actions = actions.astype(np.float32)
        delay = int(obs.get("inference_delay", 0))
        if delay:
            actions[:delay] = obs["prev_actions"][:delay]
        return {"actions": actions, "nfe": 1, "ood": False, "ood_score": 0.0, "call": call}


def executed(reply: dict[str, Any]) -> float:
    return float(reply["actions"][0])


def test_warm_start_sends_the_unexecuted_rest_at_each_replan() -> None:
    policy = ScriptedChunks()
    broker = ActionChunkBroker(policy, warm_start=True)
    replies = [broker.infer({"step": t}) for t in range(20)]
    assert [r["step"] for r in policy.requests] == [0, 8, 16]
    assert "prev_actions" not in policy.requests[0]  # nothing to continue from yet
    for call in (1, 2):
        sent = policy.requests[call]["prev_actions"]
        assert sent.shape == (HORIZON - STEPS_PER_CALL, DIM)
        np.testing.assert_array_equal(sent[:, 0], 100.0 * (call - 1) + np.arange(8, 16))
        assert "inference_delay" not in policy.requests[call]
    assert [executed(r) for r in replies[7:10]] == [7.0, 100.0, 101.0]  # new chunk from index 0


def test_real_time_mode_plans_ahead_by_the_measured_delay() -> None:
    policy = ScriptedChunks(held=True)
    broker = ActionChunkBroker(policy, real_time=True)

    def step(t: int) -> dict[str, Any]:
        return broker.infer({"step": t})

    replies = [step(t) for t in range(9)]  # call 0 is answered at once (the episode's first)
    # No delay measured yet: call 1 starts at the switch (step 8) with d = 0, and the robot
    # executes the old chunk's action 8 meanwhile instead of waiting.
    assert [r["step"] for r in policy.requests] == [0, 8]
    assert policy.requests[1]["inference_delay"] == 0
    np.testing.assert_array_equal(policy.requests[1]["prev_actions"][:, 0], np.arange(8, 16))
    assert executed(replies[8]) == 8.0 and broker.in_flight
    policy.gate(1).set()
    wait_for(lambda: not broker.in_flight, 10.0, "call 1 to come back")
    replies.append(step(9))  # call 1 took one control step: its chunk from index 1
    assert replies[9]["replanned"] and replies[9]["chunk_step"] == 1
    assert executed(replies[9]) == 101.0 and broker.delay_estimate == 1

    # d = 1 now: call 2 starts when one step is left before the switch (chunk index 7), and
    # commits that step's action; it is held for three steps.
    while not broker.in_flight:  # set when the call starts (its request is sent on a thread)
        replies.append(step(len(replies)))
    wait_for(lambda: len(policy.requests) == 3, 10.0, "call 2 to reach the policy")
    launch = len(replies) - 1
    assert replies[launch]["chunk_step"] == 7 and executed(replies[launch]) == 107.0
    assert policy.requests[2]["inference_delay"] == 1
    np.testing.assert_array_equal(policy.requests[2]["prev_actions"][:, 0], 100 + np.arange(7, 16))
    for _ in range(2):
        replies.append(step(len(replies)))  # still the old chunk: 108, 109
    assert [executed(r) for r in replies[-2:]] == [108.0, 109.0]
    policy.gate(2).set()
    wait_for(lambda: not broker.in_flight, 10.0, "call 2 to come back")
    replies.append(step(len(replies)))
    assert replies[-1]["replanned"] and replies[-1]["chunk_step"] == 3
    assert replies[-1]["inference_delay"] == 1
    assert executed(replies[-1]) == 203.0 and broker.delay_estimate == 3

    # d = 3: call 3 starts three steps before the switch (chunk index 5) with d = 3.
    while not broker.in_flight:
        replies.append(step(len(replies)))
    wait_for(lambda: len(policy.requests) == 4, 10.0, "call 3 to reach the policy")
    assert replies[-1]["chunk_step"] == 5 and policy.requests[3]["inference_delay"] == 3
    policy.gate(3).set()
    broker.close()


def test_the_reply_of_a_late_call_is_awaited_only_when_the_chunk_runs_out() -> None:
    policy = ScriptedChunks(held=True)
    broker = ActionChunkBroker(policy, real_time=True)
    replies = [broker.infer({"step": t}) for t in range(16)]  # call 1 out since step 8
    assert [executed(r) for r in replies[8:]] == [float(i) for i in range(8, 16)]
    releaser = threading.Timer(0.0, policy.gate(1).set)  # released while the broker waits
    releaser.start()
    last = broker.infer({"step": 16})  # chunk 0 has run out: this step waits for call 1
    releaser.join()
    assert last["replanned"] and last["chunk_step"] == 8 and executed(last) == 108.0
    broker.close()


def test_modes_are_checked() -> None:
    with pytest.raises(ValueError, match="pick one"):
        ActionChunkBroker(ScriptedChunks(), prefetch=True, real_time=True)
    with pytest.raises(ValueError, match="delay_window"):
        ActionChunkBroker(ScriptedChunks(), real_time=True, delay_window=0)


@pytest.mark.parametrize("mode", ["default", "warm", "prefetch", "real_time"])
def test_complete_runs_on_the_calling_thread_for_sent_observations_only(mode: str) -> None:
    """What ``complete`` adds (a camera frame) is made for the observations the broker sends,
    on the robot's own thread (the simulator is not thread-safe), and nowhere else."""
    policy = ScriptedChunks()
    completed: list[tuple[int, str]] = []

    def complete(obs: dict[str, Any]) -> dict[str, Any]:
        completed.append((obs["step"], threading.current_thread().name))
        return {**obs, "frame": obs["step"]}

    flags = {"default": {}, "warm": {"warm_start": True}, "prefetch": {"prefetch": True},
             "real_time": {"real_time": True}}[mode]  # fmt: skip
    broker = ActionChunkBroker(policy, complete=complete, **flags)
    caller = threading.current_thread().name
    for t in range(20):
        broker.infer({"step": t})
        # A call started ahead (prefetch, real time) is answered before the next step.
        wait_for(lambda: not broker.in_flight, 10, "the call started ahead")
    broker.close()
    sent = [r["step"] for r in policy.requests]
    assert len(sent) >= 3 and [step for step, _ in completed] == sent
    assert all(thread == caller for _, thread in completed)
    assert all(r["frame"] == r["step"] for r in policy.requests)  # each completed when sent
