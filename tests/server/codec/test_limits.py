"""The decode limits follow the served models' specs (``codec/limits.py``), every decoder
applies them before or while it parses, and decoding that may be long runs off the event loop
within a budget (``codec/offload.py``).

Mostly in-process: the limits are derived from ``ModelMetadata`` alone. The last test serves
a tiny model with a camera and checks end to end that its image sizes pass and no more.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
from server_harness import ServerFactory, make_repository

from geco.config import EncoderConfig, MLPConfig
from geco.data import EpisodeDataset
from geco.observation import MAX_PROMPT_CHARS
from geco.recipe import config_for_dataset
from geco.toy import IMAGE_KEY, PROMPT_KEY, STATE_KEY, label_image, label_state, make_toy_dataset
from geco.training import TrainConfig, Trainer
from geco_client import msgpack_numpy
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_client.proto.inference import grpc_inference_pb2 as ipb
from geco_client.wire import PARAMETER_KEYS
from geco_server.codec import items as scoring_items
from geco_server.codec.bodies import check_json, decode_body, decode_frame
from geco_server.codec.limits import DecodeLimits, Limit, LimitExceeded
from geco_server.codec.offload import DecodeBudget, Decoder
from geco_server.grpc.bounds import check_message, request_shapes
from geco_server.grpc.server import server_options
from geco_server.runtime.errors import InvalidRequest, Overloaded
from geco_server.runtime.metadata import (
    ActionSpec,
    FeatureSpec,
    ModelMetadata,
    OodSetup,
    Replanning,
    SamplerDefaults,
)
from geco_server.runtime.settings import ServerSettings

SETTINGS = ServerSettings()


def metadata(name: str, *features: FeatureSpec, horizon: int = 8, dim: int = 2) -> ModelMetadata:
    return ModelMetadata(
        model=name,
        name=name,
        version="1",
        objective="geco",
        network="mlp",
        observation=features,
        prompts=("go",),
        action=ActionSpec("actions", horizon, dim, horizon // 2),
        sampler=SamplerDefaults(10, 0.1, (0.1,)),
        ood=OodSetup("score", None),
        replanning=Replanning("cold", horizon // 2, ()),
    )


STATE = FeatureSpec(STATE_KEY, "state", "float32", (39,))
PROMPT = FeatureSpec(PROMPT_KEY, "prompt", "string", ())
CAMERA = FeatureSpec(IMAGE_KEY, "image", "uint8", (16, 16, 3))
ARM = metadata("arm", STATE, PROMPT, horizon=16, dim=4)
EYES = metadata("eyes", FeatureSpec(STATE_KEY, "state", "float32", (2,)), CAMERA, PROMPT)


def limits(meta: ModelMetadata = ARM, **settings: int) -> DecodeLimits:
    return DecodeLimits.for_model(meta, ServerSettings(**settings))


def refusal(fn, *args):  # type: ignore[no-untyped-def]
    with pytest.raises(LimitExceeded) as info:
        fn(*args)
    return info.value.message


# --- the limits follow the spec -------------------------------------------------------------


def test_limits_are_derived_from_the_spec() -> None:
    arm = limits()
    assert arm.features == 2 and arm.inputs == 3  # + the warm-start prev_actions
    assert arm.entries == 2 + len(PARAMETER_KEYS)
    assert arm.max_elements == 16 * 4  # prev_actions [horizon, dim] is the largest tensor
    assert arm.max_str_bytes == 4 * MAX_PROMPT_CHARS
    assert arm.max_bin_bytes == 4 * MAX_PROMPT_CHARS  # the prompt is larger than 64 x 8 bytes
    assert arm.msgpack() == {
        "max_map_len": arm.entries,
        "max_array_len": 64,
        "max_str_len": 8192,
        "max_bin_len": 8192,
        "max_ext_len": 16,
        "max_containers": 1 + 2 * arm.inputs + arm.nested_lists + len(PARAMETER_KEYS),
    }
    # Bodies: a few kilobytes, the prompt's worst case dominating.
    assert 8192 < arm.msgpack_bytes < 20_000
    assert 12 * MAX_PROMPT_CHARS < arm.json_bytes < 40_000
    assert arm.json_separators == 2 * (39 + 64) + MAX_PROMPT_CHARS + 256
    # OIP: --max-batch-size rows of that.
    assert arm.rows == 32
    wide = limits(max_batch_size=64)
    assert wide.oip_json_bytes > 1.9 * arm.oip_json_bytes
    assert wide.oip_json_separators > 1.9 * arm.oip_json_separators


def test_a_camera_model_allows_its_image_sizes_and_no_more() -> None:
    eyes = limits(EYES)
    pixels = 16 * 16 * 3
    # A bin holds the image at 8 bytes a pixel, or a prompt as UTF-8: the larger of the two.
    assert eyes.max_elements == pixels
    assert eyes.max_bin_bytes == max(8 * pixels, 4 * MAX_PROMPT_CHARS) == 8192
    image = label_image(1, 3)  # uint8 [16, 16, 3]
    for sent in (image, image.astype(np.int64), image.tolist()):  # every form the server takes
        frame = msgpack_numpy.packb({STATE_KEY: [0.0, 1.0], IMAGE_KEY: sent, PROMPT_KEY: "go"})
        assert np.array_equal(np.asarray(decode_frame(frame, "frame", eyes)[IMAGE_KEY]), image)
        body = json.dumps({STATE_KEY: [0.0, 1.0], IMAGE_KEY: image.tolist(), PROMPT_KEY: "go"})
        assert decode_body(body.encode(), "application/json", eyes)[PROMPT_KEY] == "go"
    # A 24 x 24 image at the widest dtype: past the bin limit.
    bigger = np.zeros((24, 24, 3), np.int64)
    frame = msgpack_numpy.packb({STATE_KEY: [0.0, 1.0], IMAGE_KEY: bigger, PROMPT_KEY: "go"})
    message = refusal(decode_frame, frame, "frame", eyes)
    assert message == (
        f"frame: a bin of {bigger.nbytes} bytes exceeds the limit of 8192 for model 'eyes'"
    )
    # A 64 x 64 image as JSON: past the separators (and soon the bytes) a 16 x 16 one needs.
    big = json.dumps({STATE_KEY: [0.0, 1.0], IMAGE_KEY: np.zeros((64, 64, 3), int).tolist()})
    assert "more than the limit of" in refusal(decode_body, big.encode(), "application/json", eyes)
    # Every bound grows with the camera: a model without one would refuse these bodies.
    assert eyes.msgpack_bytes >= 16 * pixels and eyes.msgpack_bytes > limits().msgpack_bytes
    assert eyes.json_bytes >= 48 * pixels and eyes.json_bytes > limits().json_bytes
    assert eyes.json_separators >= 2 * pixels
    assert eyes.oip_binary_bytes >= eyes.rows * pixels


def test_the_grpc_receive_limit_is_what_the_specs_need_at_most_the_flag() -> None:
    small = DecodeLimits.for_models({"arm": ARM}, SETTINGS)
    assert small.grpc_message_bytes == max(
        small.of("arm").grpc_bytes, small.of("arm").oip_grpc_bytes
    )
    assert small.grpc_message_bytes < 512 * 1024  # the 64 MiB flag is far above
    # Two 1200 x 1200 cameras need more than gRPC's 4 MiB default...
    camera = FeatureSpec("cam", "image", "uint8", (1200, 1200, 3))
    big = DecodeLimits.for_models({"arm": ARM, "big": metadata("big", camera, camera)}, SETTINGS)
    assert big.grpc_message_bytes > 4 * 2**20
    assert big.grpc_message_bytes == SETTINGS.max_request_bytes  # 32 rows of them: the flag
    options = dict(server_options(SETTINGS, small.grpc_message_bytes))
    assert options["grpc.max_receive_message_length"] == small.grpc_message_bytes
    assert options["grpc.max_send_message_length"] == SETTINGS.max_request_bytes
    # ... and the WebSocket message limit is the largest frame any model can take.
    assert small.ws_message_bytes == small.of("arm").msgpack_bytes
    assert big.ws_message_bytes == SETTINGS.ws_max_size


# --- msgpack: refused while parsing, naming the limit ---------------------------------------


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ({f"k{i}": i for i in range(10)}, "frame: a map of 10 entries exceeds the limit of 9"),
        ({"k": list(range(65))}, "frame: an array of 65 items exceeds the limit of 64"),
        ({"k": "x" * 8193}, "frame: a string of 8193 bytes exceeds the limit of 8192"),
        ({"k": b"x" * 8193}, "frame: a bin of 8193 bytes exceeds the limit of 8192"),
        ({"k": [[[[[0]]]]] * 30}, "frame: more than"),
    ],
    ids=["map", "array", "str", "bin", "containers"],
)
def test_msgpack_structures_past_a_limit_are_refused_naming_it(value: object, message: str) -> None:
    got = refusal(decode_frame, msgpack.packb(value), "frame", limits())
    assert got.startswith(message) and got.endswith("for model 'arm'"), got


def test_a_map_of_800k_keys_costs_nothing_to_refuse() -> None:
    import time

    body = msgpack.packb({f"k{i}": i for i in range(800_000)})
    cap = limits().msgpack_bytes
    with_cap = limits()
    started = time.perf_counter()
    assert refusal(decode_frame, body, "body", with_cap) == (
        f"body of {len(body)} bytes exceeds the limit of {cap} bytes for model 'arm'"
    )
    # Under a byte cap big enough to let it in, the map is refused at its header.
    roomy = DecodeLimits(**{**with_cap.__dict__, "msgpack_bytes": len(body)})
    assert refusal(decode_frame, body, "body", roomy).startswith(
        "body: a map of 800000 entries exceeds the limit of 9"
    )
    assert time.perf_counter() - started < 0.05  # decoding it would take ~0.7 s


def test_big_messages_decode_in_pieces_to_the_same_value() -> None:
    value = {"a": np.arange(100_000), "b": [1, 2, 3], "c": "x" * 10}
    data = msgpack_numpy.packb(value)
    for read_size in (None, 7, 4096, len(data) + 1):
        got = msgpack_numpy.unpackb(data, read_size=read_size)
        assert np.array_equal(got["a"], value["a"]) and got["b"] == [1, 2, 3]
    with pytest.raises(msgpack_numpy.CodecError, match="trailing bytes"):
        msgpack_numpy.unpackb(data + b"\0", read_size=7)
    with pytest.raises(msgpack_numpy.CodecError, match="incomplete"):
        msgpack_numpy.unpackb(data[:-1], read_size=7)
    with pytest.raises(msgpack_numpy.LimitError) as info:
        msgpack_numpy.unpackb(data, read_size=7, max_bin_len=100)
    assert (info.value.what, info.value.size, info.value.limit) == ("bin", 800_000, 100)


# --- JSON: bytes and separators before parsing ----------------------------------------------


def test_json_bodies_are_bounded_in_bytes_and_separators_before_parsing() -> None:
    arm = limits()
    numbers = b"[" + b"0," * 2999 + b"0]"  # 6 kB, under the byte cap
    body = b'{"observation/state": ' + numbers + b"}"
    assert refusal(decode_body, body, "application/json", arm) == (
        f"body holds 3001 separators (',' '[' '{{'), more than the limit of "
        f"{arm.json_separators} for model 'arm'"
    )
    huge = b'{"observation/state": ' + b"[" + b"0," * 1_499_999 + b"0]}"
    assert refusal(decode_body, huge, "application/json", arm).startswith(
        f"body of {len(huge)} bytes exceeds the limit of {arm.json_bytes} bytes"
    )
    good = json.dumps({STATE_KEY: [0.5] * 39, PROMPT_KEY: "é" * MAX_PROMPT_CHARS}, indent=4)
    assert decode_body(good.encode(), "application/json", arm)[PROMPT_KEY] == "é" * 2048
    escaped = json.dumps({PROMPT_KEY: "\U0001f600" * MAX_PROMPT_CHARS})  # 12 bytes a character
    assert len(decode_body(escaped.encode(), "application/json", arm)[PROMPT_KEY]) == 2048
    with pytest.raises(InvalidRequest, match="not valid JSON"):  # was a 500 (ValueError)
        decode_body(b'{"seed": ' + b"1" * 5000 + b"}", "application/json", arm)
    check_json(b"[1, 2]", "x", 6, 2, "m")
    with pytest.raises(LimitExceeded, match="x holds 3 separators"):
        check_json(b"[1,2,3]", "x", 100, 2, "m")


# --- gRPC: fields counted on the wire before protobuf parses --------------------------------


def test_grpc_messages_are_counted_on_the_wire_before_they_are_parsed() -> None:
    served = DecodeLimits.for_models({"arm": ARM}, SETTINGS)
    shapes = request_shapes(served)
    infer = shapes["/geco.v1.PolicyService/Infer"]
    model_infer = shapes["/inference.GRPCInferenceService/ModelInfer"]
    many = pb.InferRequest(model="arm")
    for i in range(20_000):
        many.observation[f"{i:06d}"].dtype = ""
    with pytest.raises(LimitExceeded, match="3 observation tensors exceed the limit of 2"):
        check_message(many.SerializeToString(), infer)
    inputs = ipb.ModelInferRequest(inputs=[ipb.ModelInferRequest.InferInputTensor()] * 100_000)
    with pytest.raises(LimitExceeded, match="4 inputs exceed the limit of 3"):
        check_message(inputs.SerializeToString(), model_infer)
    prompts = ipb.InferTensorContents(bytes_contents=[b""] * 100_000)
    one = ipb.ModelInferRequest(inputs=[ipb.ModelInferRequest.InferInputTensor(contents=prompts)])
    with pytest.raises(LimitExceeded, match="BYTES elements exceed the limit"):
        check_message(one.SerializeToString(), model_infer)
    # A full legitimate batch passes: 32 rows, raw or typed, the longest prompts.
    tensor = ipb.ModelInferRequest.InferInputTensor
    typed = ipb.ModelInferRequest(
        model_name="arm",
        inputs=[
            tensor(name=STATE_KEY, datatype="FP32", shape=[32, 39],
                   contents=ipb.InferTensorContents(fp32_contents=[0.5] * 32 * 39)),
            tensor(name=PROMPT_KEY, datatype="BYTES", shape=[32],
                   contents=ipb.InferTensorContents(bytes_contents=[b"y" * 8192] * 32)),
        ],
    )  # fmt: skip
    data = typed.SerializeToString()
    assert len(data) < served.grpc_message_bytes
    check_message(data, model_infer)
    check_message(b"\xff" * 20_000, model_infer)  # malformed: left to protobuf


# --- off the loop, within a budget ----------------------------------------------------------


def test_big_decodes_run_in_the_pool_small_ones_on_the_loop() -> None:
    async def main() -> tuple[str, str]:
        decoder = Decoder(DecodeBudget(1 << 20), offload_bytes=100)
        small = await decoder.run(100, "c", lambda: threading.current_thread().name)
        big = await decoder.run(101, "c", lambda: threading.current_thread().name)
        assert decoder.budget.in_decode == 0 and not decoder.budget.busy
        return small, big

    small, big = asyncio.run(main())
    assert small == threading.current_thread().name and big.startswith("geco-decode")


async def settle() -> None:
    """Let every ready task run until it blocks: yields to the loop, no time passes."""
    for _ in range(20):
        await asyncio.sleep(0)


def test_the_decode_budget_is_global_and_one_big_decode_per_connection() -> None:
    async def main() -> None:
        budget = DecodeBudget(total_bytes=100, wait_s=0.2)
        await budget.acquire(60, "a")
        # The same connection waits for its first decode, even with room left.
        second = asyncio.ensure_future(budget.acquire(10, "a"))
        await settle()
        assert not second.done()
        # Another connection fits beside it; a third would pass the budget and waits.
        await budget.acquire(40, "b")
        third = asyncio.ensure_future(budget.acquire(55, "c"))
        await settle()
        assert not third.done()
        budget.release(60, "a")  # room for the second (same connection), not the third
        await asyncio.wait_for(second, 1.0)
        assert not third.done()
        with pytest.raises(Overloaded, match="more than the server's budget of 100 bytes"):
            await third  # still no room after wait_s: 503
        budget.release(10, "a")
        budget.release(40, "b")
        assert budget.in_decode == 0 and not budget.busy and not budget.waiters
        await budget.acquire(500, "d")  # larger than the whole budget: runs alone
        budget.release(500, "d")

    asyncio.run(main())


# --- scoring: item by item, each within the limits ------------------------------------------


def take_all(body: bytes, content_type: str, meta: ModelMetadata = ARM) -> list:  # type: ignore[type-arg]
    source = scoring_items.item_source(body, content_type, limits(meta), 64 * 2**20)
    items = []
    while chunk := source.take():
        assert len(chunk) <= scoring_items.CHUNK_ITEMS
        items += chunk
    return items


def test_scoring_bodies_decode_item_by_item_in_every_form() -> None:
    n = 600
    states = np.random.default_rng(0).random((n, 39), dtype=np.float32)
    prompts = [f"task {i % 3}" for i in range(n)]
    buffer = io.BytesIO()
    np.savez(buffer, **{STATE_KEY: states, PROMPT_KEY: np.array(prompts)})
    lines = "\n".join(json.dumps({STATE_KEY: s.tolist(), PROMPT_KEY: p}) for s, p in
                      zip(states, prompts, strict=True))  # fmt: skip
    bodies = {
        "list": (msgpack_numpy.packb([{STATE_KEY: s, PROMPT_KEY: p} for s, p in
                                      zip(states, prompts, strict=True)]), "application/msgpack"),
        "columns": (msgpack_numpy.packb({STATE_KEY: states, PROMPT_KEY: np.array(prompts)}),
                    "application/msgpack"),
        "columns-of-lists": (msgpack_numpy.packb({STATE_KEY: states, PROMPT_KEY: prompts}),
                             "application/msgpack"),
        "npz": (buffer.getvalue(), "application/x-npz"),
        "ndjson": ((lines + "\n").encode(), "application/x-ndjson"),
    }  # fmt: skip
    for name, (body, content_type) in bodies.items():
        items = take_all(body, content_type)
        assert len(items) == n, name
        for item, state, prompt in zip(items, states, prompts, strict=True):
            assert np.allclose(np.asarray(item[STATE_KEY], np.float32), state), name
            assert item[PROMPT_KEY] == prompt, name


def test_scoring_chunks_start_small_and_double_in_every_form() -> None:
    """``/score`` takes its first chunks small (the worker starts after a few items), then
    doubles them up to ``CHUNK_ITEMS``; every form keeps to the size it is asked for."""
    from geco_server.http.scoring import chunk_sizes

    n = 600
    states = np.random.default_rng(1).random((n, 39), dtype=np.float32)
    items = [{STATE_KEY: s, PROMPT_KEY: f"task {i % 3}"} for i, s in enumerate(states)]
    columns = {STATE_KEY: states, PROMPT_KEY: np.array([item[PROMPT_KEY] for item in items])}
    buffer = io.BytesIO()
    np.savez(buffer, **columns)
    lines = "".join(json.dumps({**item, STATE_KEY: item[STATE_KEY].tolist()}) + "\n"
                    for item in items)  # fmt: skip
    bodies = {
        "list": (msgpack_numpy.packb(items), "application/msgpack"),
        "columns": (msgpack_numpy.packb(columns), "application/msgpack"),
        "npz": (buffer.getvalue(), "application/x-npz"),
        "ndjson": (lines.encode(), "application/x-ndjson"),
    }
    expected = [32, 64, 128, 256, 120]  # FIRST_CHUNK_ITEMS, doubling to CHUNK_ITEMS, the rest
    for name, (body, content_type) in bodies.items():
        source = scoring_items.item_source(body, content_type, limits(ARM), 64 * 2**20)
        sizes = []
        for size in chunk_sizes():
            chunk = source.take(size)
            if not chunk:
                break
            sizes.append(len(chunk))
        assert sizes == expected, name


@pytest.mark.parametrize(
    ("body", "content_type", "message"),
    [
        (msgpack.packb({f"k{i}": i for i in range(100_000)}), "application/msgpack",
         "the scoring body: a map of 100000 entries exceeds the limit of 9"),
        (msgpack.packb([{f"k{i}": i for i in range(1000)}]), "application/msgpack",
         "item 0: a map of 1000 entries exceeds the limit of 9"),
        (msgpack.packb([{"k": [[[[[0] * 8] * 8] * 8] * 8]}]), "application/msgpack",
         "item 0: more than"),
        (msgpack.packb([{}] * 100_000), "application/msgpack",
         "the scoring body: 100000 items exceed the limit of"),
        (b"{}\n" * 100_000, "application/x-ndjson",
         "the scoring body: 100000 lines exceed the limit of"),
        (b"[" + b"0," * 50_000 + b"0]\n", "application/x-ndjson",
         "line 1 of 100003 bytes exceeds the limit of"),
        (b'{"a": [' + b"0," * 5000 + b"0]}\n", "application/x-ndjson",
         "line 1 holds 5002 separators"),
    ],
    ids=["map", "item-map", "item-nesting", "items", "lines", "line-bytes", "line-separators"],
)  # fmt: skip
def test_scoring_items_past_a_limit_refuse_the_body_naming_it(
    body: bytes, content_type: str, message: str
) -> None:
    got = refusal(take_all, body, content_type)
    assert got.startswith(message) and got.endswith("for model 'arm'"), got


def test_npz_members_are_checked_before_they_are_inflated() -> None:
    bomb = io.BytesIO()  # 100 MB of zeros in a 100 kB archive
    np.savez_compressed(bomb, **{STATE_KEY: np.zeros((100_000_000 // 156, 39), np.float32)})
    assert len(bomb.getvalue()) < 1_000_000
    got = refusal(take_all, bomb.getvalue(), "application/x-npz")
    assert got.startswith("the inflated archive of 10") and "limit of 67108864" in got
    wide = io.BytesIO()
    np.savez(wide, **{STATE_KEY: np.zeros((4, 1000), np.float32)})
    assert "1000 elements a row exceed the limit of 64" in refusal(
        take_all, wide.getvalue(), "application/x-npz"
    )
    many = io.BytesIO()
    np.savez(many, **{f"k{i}": np.zeros(1) for i in range(20)})
    assert "20 members exceed the limit of 9" in refusal(
        take_all, many.getvalue(), "application/x-npz"
    )


def test_every_limit_row_is_a_client_error_but_the_busy_one() -> None:
    for row in Limit:
        error = row.error("x", 2, 1, "m", things="things")
        assert error.status == (503 if row is Limit.DECODE_BUSY else 400), row
    assert math.isfinite(limits().min_item_bytes)


# --- end to end: a served camera model ------------------------------------------------------


@pytest.fixture(scope="module")
def camera_repository(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("camera")
    data = make_toy_dataset(root / "data", episodes_per_label=4, with_prompt=True, with_image=True)
    dataset = EpisodeDataset(data)
    config = config_for_dataset(
        dataset,
        network=MLPConfig(hidden_dim=16, depth=1),
        encoder=EncoderConfig(embed_dim=8, image_channels=(4, 8)),
        horizon=4,
        steps_per_call=2,
    )
    train = TrainConfig(steps=2, batch_size=8, progress=False, save_every=100)
    checkpoint = Trainer(config, train, dataset, root / "ckpt").run()
    return make_repository(root, checkpoint, "eyes")


def test_a_served_camera_model_takes_its_images_and_refuses_bigger_ones(
    camera_repository: Path, tmp_path: Path
) -> None:
    factory = ServerFactory(camera_repository, tmp_path)
    try:
        server = factory()
        image = label_image(0, 3)
        obs = {STATE_KEY: label_state(0, 3), PROMPT_KEY: "go to target 0"}
        with server.client() as http:
            for form in (image, image.astype(np.int64)):
                body = msgpack_numpy.packb({**obs, IMAGE_KEY: form})
                response = http.post("/v1/models/eyes/infer", content=body,
                                     headers={"content-type": "application/msgpack"})  # fmt: skip
                assert response.status_code == 200, response.text
            as_json = {**obs, IMAGE_KEY: image.tolist(), STATE_KEY: obs[STATE_KEY].tolist()}
            assert http.post("/v1/models/eyes/infer", json=as_json).status_code == 200
            # 32 x 32 pixels, as int64: a bin twice the largest the camera can need.
            bigger = np.zeros((32, 32, 3), np.int64)
            response = http.post(
                "/v1/models/eyes/infer",
                content=msgpack_numpy.packb({**obs, IMAGE_KEY: bigger}),
                headers={"content-type": "application/msgpack"},
            )
            assert response.status_code == 400
            assert response.json()["error"]["message"] == (
                "body: a bin of 24576 bytes exceeds the limit of 8192 for model 'eyes'"
            )
            # The same pixels as JSON lists: past the separators a 16 x 16 image takes.
            response = http.post(
                "/v1/models/eyes/infer", json={**as_json, IMAGE_KEY: bigger.tolist()}
            )
            assert response.status_code == 400
            assert "separators (',' '[' '{'), more than the limit of" in response.text
    finally:
        factory.close()
