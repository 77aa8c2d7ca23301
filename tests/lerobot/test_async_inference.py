"""``transport.AsyncInference`` on a real ``geco-serve`` process: the four calls as a stock
``RobotClient`` makes them (its pickles, its 2 MiB pieces), the errors it gets, its session,
and 1,000 hostile pickles that run nothing and stop nothing."""

from __future__ import annotations

import threading
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch
from hostile import corpus
from served import ALIAS, LeRobotServer
from wire import STATE_NAMES, Robot, features, observation, pieces, policy_setup

from geco_client.proto.lerobot import services_pb2

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.fixture
def robot(lerobot_server: LeRobotServer) -> Robot:
    r = Robot(lerobot_server.target)
    yield r
    r.close()


def code_of(call: object) -> grpc.StatusCode:
    with pytest.raises(grpc.RpcError) as info:
        call()  # type: ignore[operator]
    return info.value.code()


def test_a_chunk_as_the_client_reads_it(robot: Robot) -> None:
    robot.start()
    robot.send(observation(0))
    chunk = robot.actions()
    assert len(chunk) == 8, "actions_per_chunk"
    assert [a.timestep for a in chunk] == list(range(8)), "the first chunk starts at step 0"
    assert all(type(a).__module__ == "lerobot.async_inference.helpers" for a in chunk)
    for action in chunk:
        assert isinstance(action.action, torch.Tensor) and action.action.shape == (4,)
        assert action.action.dtype == torch.float32 and action.action.device.type == "cpu"
    assert chunk[1].timestamp > chunk[0].timestamp == 1000.0
    # The robot executed 0..7; its next observation carries 7: the chunk starts at 8.
    robot.send(observation(7))
    assert [a.timestep for a in robot.actions()] == list(range(8, 16))


def test_the_alias_and_the_0_3_layout(robot: Robot) -> None:
    robot.start(policy_setup(model=ALIAS, helpers="lerobot.scripts.server.helpers"))
    robot.send(observation(0))
    chunk = robot.actions()
    assert len(chunk) == 8
    assert type(chunk[0]).__module__ == "lerobot.scripts.server.helpers", "the client's own class"


def test_an_observation_in_many_pieces(robot: Robot) -> None:
    camera = {"corner3": (64, 64, 3)}
    names = STATE_NAMES[:4]
    robot.start(policy_setup("geco-metaworld-mt10-camera", features(names, camera)))
    frame = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    data = observation(0, state=np.zeros(4, np.float32), names=names, extra={"corner3": frame})
    assert len(pieces(data, 1000)) > 3
    robot.send(data, size=1000)  # BEGIN, MIDDLE…, END
    assert len(robot.actions()) == 8


def test_nothing_yet_is_an_empty_answer(robot: Robot) -> None:
    robot.start()
    reply = robot.stub.GetActions(services_pb2.Empty(), timeout=0.5)
    assert reply.data == b""


@pytest.mark.parametrize(
    ("setup", "code", "words"),
    [
        (policy_setup(model="lerobot/act_so100_test"), "NOT_FOUND", "never downloaded"),
        (policy_setup(feats=features(STATE_NAMES[:6])), "INVALID_ARGUMENT", "has 6"),
        (policy_setup(actions_per_chunk=50), "INVALID_ARGUMENT", "horizon of 16"),
        (
            policy_setup("geco-metaworld-mt10-camera", features(STATE_NAMES[:4])),
            "INVALID_ARGUMENT",
            "camera 'corner3'",
        ),
        (
            policy_setup(
                "geco-metaworld-mt10-camera", features(STATE_NAMES[:4], {"corner3": (480, 640, 3)})
            ),
            "INVALID_ARGUMENT",
            "[64, 64, 3]",
        ),
    ],
    ids=["unknown-model", "state-width", "chunk", "no-camera", "camera-size"],
)
def test_a_bad_setup_says_what_is_wrong(robot: Robot, setup: bytes, code: str, words: str) -> None:
    robot.stub.Ready(services_pb2.Empty(), timeout=10)
    with pytest.raises(grpc.RpcError) as info:
        robot.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=setup), timeout=10)
    assert info.value.code().name == code
    assert words in (info.value.details() or "")


def test_bad_observation_streams(robot: Robot) -> None:
    state = services_pb2.TransferState
    assert code_of(lambda: robot.send(observation(0))) == grpc.StatusCode.FAILED_PRECONDITION
    robot.start()
    begin_only = [services_pb2.Observation(transfer_state=state.TRANSFER_BEGIN, data=b"x")]
    unknown = [services_pb2.Observation(transfer_state=state.TRANSFER_UNKNOWN, data=b"x")]
    huge = [services_pb2.Observation(transfer_state=state.TRANSFER_MIDDLE, data=b"x" * 2**21)] * 4
    call = robot.stub.SendObservations
    for stream in (begin_only, unknown, huge):
        assert (
            code_of(lambda s=stream: call(iter(s), timeout=10)) == grpc.StatusCode.INVALID_ARGUMENT
        )
    wrong_task = observation(0, task=7)  # type: ignore[arg-type]
    assert code_of(lambda: robot.send(wrong_task)) == grpc.StatusCode.INVALID_ARGUMENT


def test_a_ready_from_one_robot_leaves_the_others_alone(lerobot_server: LeRobotServer) -> None:
    a, b = Robot(lerobot_server.target), Robot(lerobot_server.target)
    try:
        a.start()
        b.start()
        a.send(observation(0))
        b.stub.Ready(services_pb2.Empty(), timeout=10)  # b starts over; a is untouched
        assert len(a.actions()) == 8
        assert code_of(lambda: b.send(observation(0))) == grpc.StatusCode.FAILED_PRECONDITION
    finally:
        a.close()
        b.close()


def test_concurrent_robots_each_get_their_own_chunk(lerobot_server: LeRobotServer) -> None:
    robots = [Robot(lerobot_server.target) for _ in range(4)]
    results: dict[int, list[int]] = {}
    try:
        for r in robots:
            r.start()

        def run(i: int, r: Robot) -> None:
            r.send(observation(10 * i))
            results[i] = [a.timestep for a in r.actions()]

        threads = [threading.Thread(target=run, args=(i, r)) for i, r in enumerate(robots)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert results == {i: list(range(10 * i, 10 * i + 8)) for i in range(4)}
    finally:
        for r in robots:
            r.close()


def test_hostile_pickles_run_nothing_and_the_server_keeps_serving(
    lerobot_server: LeRobotServer, robot: Robot, tmp_path: Path
) -> None:
    canary = tmp_path / "canary"
    good = Robot(lerobot_server.target)
    refused_before = lerobot_server.process.metric(
        "geco_lerobot_refused_pickles_total", reason="global"
    )
    try:
        good.start()
        robot.start()
        cases = corpus(observation(3, must_go=False), canary, 1000)
        codes: dict[str, int] = {}
        for name, payload in cases:
            try:
                robot.send(payload)
                codes["OK"] = codes.get("OK", 0) + 1
            except grpc.RpcError as exc:
                codes[exc.code().name] = codes.get(exc.code().name, 0) + 1
                assert exc.code() == grpc.StatusCode.INVALID_ARGUMENT, (name, exc.details())
            assert not canary.exists(), f"{name} ran code"
        setups = corpus(policy_setup(), canary, 200, seed=1)
        for name, payload in setups:
            try:
                robot.stub.SendPolicyInstructions(
                    services_pb2.PolicySetup(data=payload), timeout=10
                )
            except grpc.RpcError as exc:
                assert exc.code() in (
                    grpc.StatusCode.INVALID_ARGUMENT,
                    grpc.StatusCode.NOT_FOUND,
                ), (
                    name,
                    exc.details(),
                )
        assert not canary.exists()
        assert codes.get("INVALID_ARGUMENT", 0) >= 900, codes
        good.send(observation(0))
        assert len(good.actions()) == 8, "a good robot is still answered"
        assert lerobot_server.process.process.poll() is None, "the server is still running"
        refused = lerobot_server.process.metric(
            "geco_lerobot_refused_pickles_total", reason="global"
        )
        assert refused - refused_before >= 100
    finally:
        good.close()


def test_counted_as_the_lerobot_transport(lerobot_server: LeRobotServer, robot: Robot) -> None:
    labels = {"transport": "lerobot", "model": "geco-metaworld-mt10", "outcome": "ok"}
    before = lerobot_server.process.metric("geco_requests_total", default=0.0, **labels)
    robot.start()
    robot.send(observation(0))
    robot.actions()
    after = lerobot_server.process.metric("geco_requests_total", **labels)
    assert after - before == 3, "SendPolicyInstructions, SendObservations, GetActions"
