"""The raw ASGI infer route (``http/infer.py``) answers exactly as the FastAPI route it stands in
front of: the same statuses, headers and bodies, for answers and for every refusal.

Both doors run in process over one real ``InferenceService`` (the toy model, its scheduler and
worker running), through httpx's ASGI transport; the served app (``main.py``) takes the raw one.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from integration.support import json_observation
from integration.support import observation as toy_observation

from geco.toy import PROMPT_KEY
from geco_client import msgpack_numpy
from geco_server.http.app import create_app
from geco_server.http.infer import InferRoute, infer_model
from geco_server.main import build_service
from geco_server.runtime.service import InferenceService
from geco_server.runtime.settings import ServerSettings

pytestmark = pytest.mark.timeout(120)
KEY = "route-test-key"
MSGPACK = {"content-type": "application/msgpack", "authorization": f"Api-Key {KEY}"}
TIMING = ("queue_ms", "policy_timing", "server_timing")  # measured, so never equal twice


@pytest.fixture(scope="module")
def service(toy_repository: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    keys = tmp_path_factory.mktemp("keys") / "keys.txt"
    keys.write_text(f"{KEY}\n")
    settings = ServerSettings(
        model_repository=str(toy_repository), api_key_file=str(keys), max_request_bytes=4096
    )
    service = build_service(settings)
    service.start()
    try:
        yield service
    finally:
        service.stop()


def observation() -> dict[str, Any]:
    return toy_observation(1, seed=3)


#: (name, headers, body, path): one request each door is asked.
CASES: list[tuple[str, dict[str, str], bytes, str]] = [
    ("msgpack", MSGPACK, msgpack_numpy.packb(observation()), "toy"),
    ("json", {**MSGPACK, "content-type": "application/json"},
     json.dumps(json_observation(1, seed=3)).encode(), "toy"),
    ("msgpack, json reply", {**MSGPACK, "accept": "application/json"},
     msgpack_numpy.packb(observation()), "toy"),
    ("no key", {"content-type": "application/msgpack"}, msgpack_numpy.packb(observation()), "toy"),
    ("wrong key", {**MSGPACK, "authorization": "Api-Key nope"}, b"", "toy"),
    ("unknown model", MSGPACK, msgpack_numpy.packb(observation()), "nope"),
    ("corrupt msgpack", MSGPACK, b"\xc1\xc1\xc1", "toy"),
    ("unknown parameter", MSGPACK, msgpack_numpy.packb({**observation(), "sede": 1}), "toy"),
    ("missing key", MSGPACK, msgpack_numpy.packb({PROMPT_KEY: "go to target 1"}), "toy"),
    ("too large", MSGPACK, b"\x00" * 5000, "toy"),
    ("bad timeout", {**MSGPACK, "x-request-timeout": "soon"},
     msgpack_numpy.packb(observation()), "toy"),
    ("bad max_steps", MSGPACK, msgpack_numpy.packb({**observation(), "max_steps": -1}), "toy"),
]  # fmt: skip


STATUS = {"msgpack": 200, "json": 200, "msgpack, json reply": 200, "no key": 401,
          "wrong key": 401, "unknown model": 404, "corrupt msgpack": 400,
          "unknown parameter": 400, "missing key": 400, "too large": 413, "bad timeout": 400,
          "bad max_steps": 400}  # fmt: skip


async def ask(app: Any, case: tuple[str, dict[str, str], bytes, str]) -> httpx.Response:
    _, headers, body, model = case
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
        return await client.post(f"/v1/models/{model}/infer", content=body, headers=headers)


def comparable(reply: httpx.Response) -> tuple[Any, ...]:
    kind = reply.headers.get("content-type", "")
    if kind == "application/msgpack":
        body: Any = msgpack_numpy.unpackb(reply.content)
    else:
        body = reply.json()
    if reply.status_code == 200:
        body = {k: v for k, v in body.items() if k not in TIMING}
        body["actions"] = np.asarray(body["actions"]).tolist()
    headers = {k: reply.headers.get(k) for k in ("content-type", "retry-after", "content-length")}
    if reply.status_code == 200:
        headers.pop("content-length")  # the timings' digits vary
    return reply.status_code, headers, body


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_the_raw_route_answers_as_the_fastapi_route(service: InferenceService, case: Any) -> None:
    fastapi = create_app(service)
    raw = InferRoute(service, fastapi)

    async def both() -> tuple[httpx.Response, httpx.Response]:
        return await ask(fastapi, case), await ask(raw, case)

    reference, ours = asyncio.run(both())
    assert comparable(ours) == comparable(reference)
    assert ours.status_code == STATUS[case[0]], ours.text


def test_a_server_that_is_not_ready_refuses_alike(service: InferenceService) -> None:
    fastapi = create_app(service)
    raw = InferRoute(service, fastapi)
    service.ready = False
    try:
        reference, ours = (asyncio.run(ask(app, CASES[0])) for app in (fastapi, raw))
    finally:
        service.ready = True
    assert ours.status_code == 503
    assert comparable(ours) == comparable(reference)


def test_only_posts_to_an_infer_path_take_the_raw_route(service: InferenceService) -> None:
    seen: list[str] = []

    async def behind(scope: Any, receive: Any, send: Any) -> None:
        seen.append(f"{scope['method']} {scope['path']}")
        await send({"type": "http.response.start", "status": 204, "headers": []})
        await send({"type": "http.response.body", "body": b""})

    raw = InferRoute(service, behind)

    async def requests() -> list[int]:
        transport = httpx.ASGITransport(app=raw)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            replies = [
                await client.get("/v1/models/toy/infer"),
                await client.post("/v1/models/toy/infer/"),
                await client.post("/v1/models/toy/score"),
                await client.post("/v1/models/toy/infer", content=CASES[0][2], headers=MSGPACK),
            ]
        return [r.status_code for r in replies]

    assert asyncio.run(requests()) == [204, 204, 204, 200]
    assert seen == ["GET /v1/models/toy/infer", "POST /v1/models/toy/infer/",
                    "POST /v1/models/toy/score"]  # fmt: skip


@pytest.mark.parametrize(
    ("path", "model"),
    [("/v1/models/toy/infer", "toy"), ("/v1/models//infer", None), ("/v1/models/a/b/infer", None),
     ("/v1/models/toy/inferx", None), ("/v2/models/toy/infer", None)],
)  # fmt: skip
def test_infer_paths(path: str, model: str | None) -> None:
    assert infer_model(path) == model
