"""Encoded camera images (JPEG, PNG) on every transport, against the real server.

One server on a two-camera model (``cameras.py``). PNG must give exactly the actions the raw
arrays give (same seed); JPEG at quality 90 within ``JPEG_ACTION_TOLERANCE``. Every way an
encoded image is malformed is refused 400 / INVALID_ARGUMENT naming the key, and a
decompression bomb is refused without the server's memory growing.
"""

from __future__ import annotations

import base64
import json
import struct
import subprocess
import sys
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
import tritonclient.http as th
from openpi_client.websocket_client_policy import WebsocketClientPolicy

import geco_client
from geco_client import msgpack_numpy
from geco_client.images import encode_jpeg, encode_png
from geco_client.proto.geco.v1 import policy_pb2 as pb
from geco_server.grpc.policy import encode_tensor

from .cameras import BIG, JPEG_ACTION_TOLERANCE, MODEL, SMALL, camera_observation, camera_repository
from .support import ServerFactory, ServerProcess, error_of, server_env

pytestmark = pytest.mark.timeout(120)
SEED = 7
ENCODERS = {"png": encode_png, "jpeg": lambda image: encode_jpeg(image, 90)}
MSGPACK = {"content-type": "application/msgpack"}


@pytest.fixture(scope="module")
def server(
    tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerProcess]:
    root = tmp_path_factory.mktemp("encoded-images")
    factory = ServerFactory(camera_repository(root, tiny_checkpoint), root)
    try:
        yield factory()
    finally:
        factory.close()


@pytest.fixture(scope="module")
def raw_actions(server: ServerProcess) -> np.ndarray:
    with geco_client.connect(f"http://{server.http_target}") as policy:
        return policy.infer({**camera_observation(), "seed": SEED})["actions"]


def encoded(encoding: str, obs: dict[str, Any] | None = None) -> dict[str, Any]:
    obs = dict(obs or camera_observation())
    for key in (SMALL, BIG):
        obs[key] = ENCODERS[encoding](obs[key])
    return obs


def check(encoding: str, actions: Any, raw: np.ndarray) -> None:
    actions = np.asarray(actions, dtype=np.float32).reshape(raw.shape)
    if encoding == "png":
        np.testing.assert_array_equal(actions, raw)
    else:
        assert not np.array_equal(actions, raw)  # lossy: the pixels moved a little
        np.testing.assert_allclose(actions, raw, atol=JPEG_ACTION_TOLERANCE, rtol=0)


# --- the same actions on every transport ----------------------------------------------------


@pytest.mark.parametrize("scheme", ["ws", "http", "grpc"])
@pytest.mark.parametrize("encoding", ["png", "jpeg"])
def test_the_client_encodes_and_gets_the_raw_actions(
    server: ServerProcess, raw_actions: np.ndarray, scheme: str, encoding: str
) -> None:
    target = server.grpc_target if scheme == "grpc" else server.http_target
    url = f"{scheme}://{target}"
    with geco_client.connect(url, image_encoding=encoding, quality=90) as policy:
        assert policy.get_server_metadata()["image_encodings"] == ["raw", "jpeg", "png"]
        reply = policy.infer({**camera_observation(), "seed": SEED})
    check(encoding, reply["actions"], raw_actions)


@pytest.mark.parametrize("encoding", ["png", "jpeg"])
def test_http_json_takes_base64_strings(
    server: ServerProcess, raw_actions: np.ndarray, encoding: str
) -> None:
    obs = encoded(encoding)
    body = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in obs.items()}
    for key in (SMALL, BIG):
        body[key] = base64.b64encode(obs[key]).decode()
    with server.client() as http:
        response = http.post(f"/v1/models/{MODEL}/infer", json={**body, "seed": SEED})
    assert response.status_code == 200, response.text
    check(encoding, response.json()["actions"], raw_actions)


def test_the_stock_openpi_client_sends_the_bytes_itself(
    server: ServerProcess, raw_actions: np.ndarray
) -> None:
    policy = WebsocketClientPolicy("127.0.0.1", server.port)
    try:
        assert policy.get_server_metadata()["image_encodings"] == ["raw", "jpeg", "png"]
        for encoding in ("png", "jpeg"):
            check(
                encoding, policy.infer({**encoded(encoding), "seed": SEED})["actions"], raw_actions
            )
        bad = {**encoded("png"), SMALL: b"GIF89a not an image"}
        with pytest.raises(RuntimeError, match=f"INVALID_ARGUMENT: image '{SMALL}'"):
            policy.infer(bad)
    finally:
        policy._ws.close()


def test_geco_v1_encoded_images_field(server: ServerProcess, raw_actions: np.ndarray) -> None:
    obs = encoded("png")
    request = pb.InferRequest(model=MODEL, prompt=obs.pop("prompt"))
    request.parameters.seed = SEED
    for key, value in obs.items():
        if isinstance(value, bytes):
            request.encoded_images[key] = value
        else:
            request.observation[key].CopyFrom(encode_tensor(value))
    stub = server.policy_stub()
    reply = stub.Infer(request, timeout=30)
    actions = np.frombuffer(reply.actions.data, "<f4").reshape(raw_actions.shape)
    check("png", actions, raw_actions)
    assert list(stub.GetMetadata(pb.GetMetadataRequest(), timeout=10).image_encodings) == [
        "raw", "jpeg", "png"
    ]  # fmt: skip
    request.encoded_images[SMALL] = encode_png(camera_observation()[SMALL][:, :16])
    with pytest.raises(grpc.RpcError) as info:
        stub.Infer(request, timeout=30)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert f"image '{SMALL}': PNG of 16x24 pixels" in info.value.details()


def _triton_inputs(obs: dict[str, Any], binary: bool) -> list[th.InferInput]:
    inputs = []
    for key, value in obs.items():
        if isinstance(value, str):
            tensor = th.InferInput(key, [1], "BYTES")
            tensor.set_data_from_numpy(np.asarray([value.encode()], dtype=object), binary)
        elif isinstance(value, bytes):
            tensor = th.InferInput(key, [1], "BYTES")
            data = value if binary else base64.b64encode(value)  # JSON carries base64 text
            tensor.set_data_from_numpy(np.asarray([data], dtype=object), binary)
        else:
            array = np.asarray(value)[None]
            datatype = "UINT8" if array.dtype == np.uint8 else "FP32"
            tensor = th.InferInput(key, list(array.shape), datatype)
            tensor.set_data_from_numpy(array, binary)
        inputs.append(tensor)
    return inputs


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "json"])
def test_oip_rest_bytes_inputs_via_tritonclient(
    server: ServerProcess, raw_actions: np.ndarray, binary: bool
) -> None:
    client = th.InferenceServerClient(server.http_target)
    meta = client.get_model_metadata(MODEL)
    properties = meta.get("properties", {})
    assert properties["image_encodings"] == "raw,jpeg,png"
    for encoding in ("png", "jpeg"):
        inputs = _triton_inputs(encoded(encoding), binary)
        result = client.infer(MODEL, inputs, parameters={"seed": SEED})
        check(encoding, result.as_numpy("actions")[0], raw_actions)
    client.close()


def test_oip_grpc_bytes_inputs_via_tritonclient(
    server: ServerProcess, raw_actions: np.ndarray, tmp_path: Path
) -> None:
    obs = camera_observation()
    images = {"raw": {SMALL: obs[SMALL].tolist(), BIG: obs[BIG].tolist()}}
    for encoding, encode in ENCODERS.items():
        images[encoding] = {k: base64.b64encode(encode(obs[k])).decode() for k in (SMALL, BIG)}
    spec = {"state": obs["observation/state"].tolist(), "prompt": obs["prompt"], "seed": SEED}
    spec_path = tmp_path / "spec.json"
    spec_path.write_text(json.dumps({**spec, "images": images}))
    peer = Path(__file__).with_name("triton_images_peer.py")
    done = subprocess.run(
        [sys.executable, str(peer), server.grpc_target, MODEL, str(spec_path)],
        capture_output=True, text=True, timeout=60, env=server_env(),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-4000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    np.testing.assert_array_equal(np.asarray(out["raw"], np.float32), raw_actions)
    check("png", out["png"], raw_actions)
    check("jpeg", out["jpeg"], raw_actions)
    assert out["bad"]["status"] == "StatusCode.INVALID_ARGUMENT"
    assert "truncated PNG data" in out["bad"]["message"]


def test_scoring_bodies_take_encoded_images(server: ServerProcess, raw_actions: np.ndarray) -> None:
    obs = encoded("png")
    line = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in obs.items()}
    for key in (SMALL, BIG):
        line[key] = base64.b64encode(obs[key]).decode()
    with server.client() as http:
        for body, kind in (
            (json.dumps(line).encode() + b"\n", "application/x-ndjson"),
            (
                msgpack_numpy.packb([obs, {**obs, SMALL: b"\x89PNG\r\n\x1a\n"}]),
                "application/msgpack",
            ),
        ):
            response = http.post(
                f"/v1/models/{MODEL}/score",
                params={"seed": SEED, "return_actions": "true"},
                content=body,
                headers={"content-type": kind},
            )
            assert response.status_code == 200, response.text
            lines = [json.loads(x) for x in response.text.splitlines()]
            check("png", lines[0]["actions"], raw_actions)
    assert lines[1]["error"]["key"] == SMALL
    assert "truncated PNG data" in lines[1]["error"]["message"]


def test_parquet_image_cells_are_decoded(server: ServerProcess, raw_actions: np.ndarray) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    obs = encoded("png")
    state = pa.array([obs["observation/state"].tolist()], pa.list_(pa.float32(), 2))
    table = pa.table({
        "observation.state": state,
        "observation.image": pa.array([{"bytes": obs[SMALL], "path": None}]),
        "observation.wrist_image": pa.array([{"bytes": obs[BIG], "path": None}]),
        "task": pa.array([obs["prompt"]]),
    })  # fmt: skip
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    with server.client() as http:
        response = http.post(
            f"/v1/models/{MODEL}/score",
            params={"seed": SEED, "return_actions": "true"},
            content=sink.getvalue().to_pybytes(),
            headers={"content-type": "application/vnd.apache.parquet"},
        )
    assert response.status_code == 200, response.text
    check("png", json.loads(response.text.splitlines()[0])["actions"], raw_actions)


# --- every malformed case, named ------------------------------------------------------------


def _png_with_header(width: int, height: int, idat: bytes, colour: int = 2) -> bytes:
    """A PNG whose IHDR declares ``width`` x ``height`` (any size), with ``idat`` as data."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _malformed() -> dict[str, tuple[Any, str]]:
    frame = camera_observation()[SMALL]  # 24 x 32 x 3
    png, jpeg = encode_png(frame), encode_jpeg(frame, 90)
    corrupt_png = bytearray(png)
    corrupt_png[40:48] = b"\x00" * 8  # inside IDAT: its CRC no longer matches
    corrupt_jpeg = jpeg[:-200] + b"\xff\x00" * 90 + jpeg[-20:]
    return {
        "unknown format": (b"GIF89a\x20\x00\x18\x00", "neither JPEG nor PNG"),
        "empty": (b"", "0 bytes that are neither JPEG nor PNG"),
        "wrong size": (
            encode_png(frame.transpose(1, 0, 2)),
            "PNG of 24x32 pixels (width x height), the model takes 32x24",
        ),
        "wrong size jpeg": (encode_jpeg(frame[:16], 90), "JPEG of 32x16 pixels"),
        "wrong channels": (
            encode_png(frame[..., 0]),
            "PNG with 1 channel(s) (L), the model takes 3",
        ),
        "wrong channels alpha": (
            encode_png(np.dstack([frame, frame[..., :1]])),
            "PNG with 4 channel(s) (RGBA)",
        ),
        "wrong channels jpeg": (
            encode_jpeg(frame[..., 0], 90),
            "JPEG with 1 channel(s) (grayscale)",
        ),
        "truncated png": (png[: len(png) // 2], "truncated PNG data"),
        "truncated png header": (png[:20], "truncated PNG data: the IHDR header is cut"),
        "truncated jpeg": (jpeg[: len(jpeg) // 2], "truncated JPEG data"),
        "truncated jpeg header": (jpeg[:30], "truncated JPEG data"),
        "corrupt png": (bytes(corrupt_png), "corrupt PNG data"),
        "corrupt jpeg": (corrupt_jpeg, "corrupt JPEG data"),
        "16-bit png": (png[:24] + b"\x10" + png[25:], "PNG of bit depth 16; send 8-bit"),
        "too many bytes": (
            png + b"\x00" * 9000,
            "more than the 8704 an image of [24, 32, 3] may take",
        ),
    }


MALFORMED = _malformed()


@pytest.mark.parametrize("case", list(MALFORMED))
def test_every_malformed_image_is_refused_naming_the_key(server: ServerProcess, case: str) -> None:
    data, message = MALFORMED[case]
    obs = {**encoded("png"), SMALL: data}
    with server.client() as http:
        response = http.post(
            f"/v1/models/{MODEL}/infer", content=msgpack_numpy.packb(obs), headers=MSGPACK
        )
    assert response.status_code == 400, response.text
    error = error_of(response)
    assert error["code"] == "INVALID_ARGUMENT" and error["key"] == SMALL
    assert error["message"].startswith(f"image '{SMALL}': "), error
    assert message in error["message"], error


def test_a_string_that_is_not_base64_is_named(server: ServerProcess) -> None:
    obs = camera_observation()
    body = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in obs.items()}
    with server.client() as http:
        response = http.post(f"/v1/models/{MODEL}/infer", json={**body, BIG: "not base64!"})
    error = error_of(response)
    assert response.status_code == 400 and error["key"] == BIG
    assert "a string that is not base64" in error["message"]


def _peak_rss_kb(server: ServerProcess) -> int:
    status = Path(f"/proc/{server.pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM")))


def test_bombs_are_refused_without_the_server_growing(server: ServerProcess) -> None:
    with server.client() as http:
        http.post(f"/v1/models/{MODEL}/infer", content=msgpack_numpy.packb(encoded("png")),
                  headers=MSGPACK)  # fmt: skip
        before = _peak_rss_kb(server)
        # Declared 60000 x 60000 (10.8 GB of pixels); and the spec's size with a deflate
        # stream of 200 MB of zeros (~200 KB compressed, past the bytes an image may take).
        zeros = zlib.compress(b"\x00" * (200 << 20), 9)
        bombs = {
            "declared": (_png_with_header(60000, 60000, zeros[:4096]), "PNG of 60000x60000"),
            "jpeg declared": (_jpeg_declaring(60000, 60000), "JPEG of 60000x60000"),
            "inflating": (_png_with_header(160, 144, zeros), "bytes of PNG, more than the"),
            # Within the bytes: the decoder inflates only the rows the header declares.
            "inflating within": (_png_with_header(160, 144, zeros[:120_000]), None),
        }
        for name, (data, message) in bombs.items():
            obs = {**encoded("png"), BIG: data}
            response = http.post(
                f"/v1/models/{MODEL}/infer", content=msgpack_numpy.packb(obs), headers=MSGPACK
            )
            if message is not None:
                assert response.status_code == 400, (name, response.text)
                assert message in error_of(response)["message"], name
        assert http.post(f"/v1/models/{MODEL}/infer", content=msgpack_numpy.packb(encoded("png")),
                         headers=MSGPACK).status_code == 200  # fmt: skip
    grown_mb = (_peak_rss_kb(server) - before) / 1024
    assert grown_mb < 32, f"peak RSS grew by {grown_mb:.0f} MB"


def _jpeg_declaring(width: int, height: int) -> bytes:
    frame = encode_jpeg(camera_observation()[SMALL], 90)
    start = next(i for i in range(2, len(frame)) if frame[i] == 0xFF and frame[i + 1] == 0xC0)
    return frame[: start + 5] + struct.pack(">HH", height, width) + frame[start + 9 :]
