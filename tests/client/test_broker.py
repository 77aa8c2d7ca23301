"""``ActionChunkBroker`` against the real server: replanning steps, actions, prefetch."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from integration.support import ServerProcess

import geco_client
from geco_client import ActionChunkBroker, BasePolicy

from .support import API_KEY, mt10_observation, urls


class Recording(BasePolicy):
    """The real remote policy, with every call's step and reply kept."""

    def __init__(self, policy: BasePolicy) -> None:
        self.policy, self.calls = policy, []

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        reply = self.policy.infer(obs)
        self.calls.append((obs["step"], reply))
        return reply

    def get_server_metadata(self) -> dict[str, Any]:
        return self.policy.get_server_metadata()


class StepTag(BasePolicy):
    """Strips the test's ``step`` tag before the request goes to the server."""

    def __init__(self, policy: BasePolicy) -> None:
        self.policy = policy

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        return self.policy.infer({k: v for k, v in obs.items() if k != "step"})

    def get_server_metadata(self) -> dict[str, Any]:
        return self.policy.get_server_metadata()


def drive(broker: ActionChunkBroker, steps: int) -> list[dict[str, Any]]:
    return [broker.infer({**mt10_observation(t), "seed": t, "step": t}) for t in range(steps)]


@pytest.mark.parametrize(
    ("replan", "prefetch", "call_steps", "first_index"),
    [
        (None, False, [0, 8, 16], 0),  # the model's steps_per_call (8 of 16)
        (3, False, [0, 3, 6, 9, 12, 15], 0),
        (8, True, [0, 7, 15], 1),  # each next chunk asked one step early, started at index 1
    ],
)
def test_replans_at_the_right_steps(
    shared_server: ServerProcess,
    replan: int | None,
    prefetch: bool,
    call_steps: list[int],
    first_index: int,
) -> None:
    remote = geco_client.connect(urls(shared_server)["http"], API_KEY)
    recording = Recording(StepTag(remote))
    with ActionChunkBroker(recording, replan, prefetch=prefetch) as broker:
        out = drive(broker, 18)
    assert [step for step, _ in recording.calls] == call_steps
    period = replan or 8
    for t, reply in enumerate(out):
        chunk, k = divmod(t, period)
        offset = 0 if chunk == 0 else first_index
        assert reply["actions"].shape == (4,)
        assert reply["replanned"] == (k == 0)
        assert reply["chunk_step"] == offset + k
        chunk_actions = recording.calls[chunk][1]["actions"]
        np.testing.assert_array_equal(reply["actions"], chunk_actions[offset + k])


def test_reset_drops_the_chunk(shared_server: ServerProcess) -> None:
    remote = geco_client.connect(urls(shared_server)["ws"], API_KEY)
    recording = Recording(StepTag(remote))
    with ActionChunkBroker(recording) as broker:
        drive(broker, 3)
        broker.reset()
        assert broker.infer({**mt10_observation(0), "step": 99})["replanned"]
    assert [s for s, _ in recording.calls] == [0, 99]


def test_invalid_settings(shared_server: ServerProcess) -> None:
    with geco_client.connect(urls(shared_server)["ws"], API_KEY) as remote:
        with pytest.raises(ValueError, match="replan_steps"):
            ActionChunkBroker(remote, 17)
        with pytest.raises(ValueError, match="prefetch_lead"):
            ActionChunkBroker(remote, 8, prefetch=True, prefetch_lead=9)
        with pytest.raises(ValueError, match="horizon"):
            ActionChunkBroker(remote, 12, prefetch=True, prefetch_lead=6)


@pytest.mark.parametrize("transport", ["ws", "http", "grpc"])
def test_the_defaults_follow_the_models_metadata(
    shared_server: ServerProcess, transport: str
) -> None:
    """With no options the broker replans as the model's metadata says: the bundled model
    (fine-tuned for warm replanning) warm, the toy model cold; ``warm_start=False`` still
    forces cold. The advice reaches the client on every transport."""
    with geco_client.connect(urls(shared_server)[transport], API_KEY) as remote:
        advice = remote.get_server_metadata()["replanning"]
        assert advice["mode"] == "warm" and advice["steps_per_call"] == 8
        for options, warm in [({}, True), ({"warm_start": False}, False)]:
            recording = Recording(StepTag(remote))
            broker = ActionChunkBroker(recording, **options)
            drive(broker, 9)
            assert broker.warm_start is warm
            assert [reply["warm_started"] for _, reply in recording.calls] == [False, warm]
    with geco_client.connect(urls(shared_server, "toy")[transport], API_KEY) as toy:
        assert toy.get_server_metadata()["replanning"]["mode"] == "cold"
        assert ActionChunkBroker(toy).warm_start is False
