"""``geco-score`` with several requests in flight over several replicas: answers written in
input order, pieces spread over the URLs, a refused or cut-short piece sent again (only what it
still owed), and ``--resume`` scoring only what the output does not hold.

Two replicas of the served stack in this process (``tests/inprocess.py``), each under uvicorn
on a loopback port (the client's own ``http.client`` connections are what is tested), each
behind a :class:`Gate`: an ASGI layer that records every scoring request, and on demand
answers the next ones 503 + ``Retry-After`` (a full queue) or cuts an answer off after a
number of items (a replica gone mid-answer). An item's result is the same wherever it was
sent, but for the float32 rounding of the batch it was computed in (``test_score.same``).
"""

from __future__ import annotations

import asyncio
import csv
import io
import json
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import httpx
import numpy as np
import pytest
import uvicorn
from inprocess import InProcessServer
from integration.support import json_observation
from waiting import wait_for

from geco_client import msgpack_numpy
from geco_client.score import main
from geco_client.score_input import read_input
from geco_client.score_output import open_output

from .test_score import same

pytestmark = pytest.mark.timeout(120)
N = 40
SEED = 7
WAIT_S = 20.0


@dataclass
class Gate:
    """An ASGI layer before the app: records each scoring request's (items, seed); refuses
    the next ``refuse`` with 503 ``RESOURCE_EXHAUSTED`` + ``Retry-After: 1``; cuts the
    answer of the next ``cut`` after ``cut_after`` item lines (the connection dropped);
    begins the service's drain once it has answered ``drain_after`` item lines."""

    app: Any
    service: Any
    requests: list[tuple[int, int | None]] = field(default_factory=list)
    refuse: int = 0
    cut: int = 0
    cut_after: int = 0
    drain_after: int | None = None

    def reset(self) -> None:
        self.requests.clear()
        self.refuse = self.cut = self.cut_after = 0

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or not scope["path"].endswith("/score"):
            return await self.app(scope, receive, send)
        chunks, more = [], True
        while more:
            message = await receive()
            chunks.append(message.get("body", b""))
            more = message.get("more_body", False)
        body = b"".join(chunks)
        seed = parse_qs(scope["query_string"].decode()).get("seed", [None])[0]
        items = sum(1 for line in body.split(b"\n") if line.strip())
        self.requests.append((items, None if seed is None else int(seed)))
        if self.refuse:
            self.refuse -= 1
            error = {"error": {"code": "RESOURCE_EXHAUSTED", "message": "queue full"}}
            await send({
                "type": "http.response.start", "status": 503,
                "headers": [(b"content-type", b"application/json"), (b"retry-after", b"1")],
            })  # fmt: skip
            await send({"type": "http.response.body", "body": json.dumps(error).encode()})
            return None
        sent = [False]

        async def replay() -> Any:
            if sent[0]:
                return await receive()
            sent[0] = True
            return {"type": "http.request", "body": body, "more_body": False}

        cut, lines = self.cut > 0, [0]
        self.cut -= cut

        async def watched(message: Any) -> None:
            if message["type"] == "http.response.body":
                body = message.get("body", b"")
                room = self.cut_after - lines[0]
                if cut and body.count(b"\n") > room:
                    head = b"".join(body.splitlines(keepends=True)[:room])
                    await send({"type": "http.response.body", "body": head, "more_body": True})
                    raise ConnectionResetError("the replica went away")
                lines[0] += body.count(b"\n")
            await send(message)
            if self.drain_after is not None and lines[0] >= self.drain_after:
                self.service.begin_drain()

        return await self.app(scope, replay, watched)


@dataclass
class Replica:
    served: InProcessServer
    gate: Gate
    server: uvicorn.Server
    thread: threading.Thread

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.servers[0].sockets[0].getsockname()[1]}"

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(WAIT_S)
        self.served.stop()


def start_replica(repository: Path) -> Replica:
    served = InProcessServer.start(repository, "--batching", "none", "--max-batch-size", "4")
    gate = Gate(served.app, served.service)
    config = uvicorn.Config(
        gate, host="127.0.0.1", port=0, lifespan="off", log_config=None, access_log=False
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=lambda: asyncio.run(server.serve()), daemon=True)
    thread.start()
    wait_for(lambda: server.started, WAIT_S, "uvicorn to listen")
    return Replica(served, gate, server, thread)


@pytest.fixture(scope="module")
def replicas(toy_repository: Path) -> Iterator[list[Replica]]:
    started: list[Replica] = []
    try:
        started.extend(start_replica(toy_repository) for _ in range(2))
        yield started
    finally:
        for replica in started:
            replica.stop()


@pytest.fixture
def pair(replicas: list[Replica]) -> list[Replica]:
    for replica in replicas:
        replica.gate.reset()
    return replicas


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("score") / "episode.jsonl"
    path.write_text("".join(json.dumps(json_observation(i)) + "\n" for i in range(N)))
    return path


def score_directly(replica: Replica, recording: Path) -> list[dict[str, Any]]:
    """The whole file in one request to one replica, as posted directly."""
    response = httpx.post(
        f"{replica.url}/v1/models/toy/score",
        params={"seed": SEED},
        content=recording.read_bytes(),
        headers={"Content-Type": "application/x-ndjson"},
        timeout=60,
    )
    assert response.status_code == 200, response.text
    return [json.loads(line) for line in response.text.splitlines()]


@pytest.fixture(scope="module")
def reference(replicas: list[Replica], recording: Path) -> list[dict[str, Any]]:
    return score_directly(replicas[0], recording)


def score(
    capsys: pytest.CaptureFixture[str], recording: Path, output: Path, *flags: str
) -> tuple[int, dict[str, Any] | None, str]:
    code = main([str(recording), "--output", str(output), "--seed", str(SEED), "--no-progress",
                 *flags])  # fmt: skip
    captured = capsys.readouterr()
    return code, json.loads(captured.out) if captured.out.strip() else None, captured.err


def results(output: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in output.read_text().splitlines()]


def test_pieces_in_flight_come_back_in_input_order_spread_over_the_urls(
    pair: list[Replica],
    recording: Path,
    reference: list[dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    output = tmp_path / "out.jsonl"
    # one URL repeated, one in a comma list: both flag forms
    code, summary, err = score(
        capsys, recording, output, "--server", pair[0].url, "--server", f"{pair[1].url},",
        "--concurrency", "6", "--batch", "3",
    )  # fmt: skip
    assert code == 0, err
    assert same(results(output), reference[:-1])  # in input order, each item once
    assert same(summary, reference[-1]["summary"])
    sent = [r for replica in pair for r in replica.gate.requests]
    pieces = -(-N // 3)
    assert sorted(seed for _, seed in sent) == [SEED + 3 * i for i in range(pieces)]
    assert sum(items for items, _ in sent) == N
    # least in flight first: neither replica got everything
    assert all(len(replica.gate.requests) >= pieces // 4 for replica in pair), sent


def test_a_refused_piece_waits_its_retry_after_or_goes_to_another_replica(
    pair: list[Replica],
    recording: Path,
    reference: list[dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    pair[0].gate.refuse = 2
    output = tmp_path / "out.jsonl"
    code, summary, err = score(
        capsys, recording, output, "--server", f"{pair[0].url},{pair[1].url}",
        "--concurrency", "2", "--batch", "10",
    )  # fmt: skip
    assert code == 0, err
    assert same(results(output), reference[:-1]) and same(summary, reference[-1]["summary"])
    assert "requests sent again" in err
    # one URL only (a load balancer): the piece waits out the Retry-After, then goes again
    pair[1].gate.reset()
    pair[1].gate.refuse = 1
    code, summary, err = score(
        capsys, recording, output, "--server", pair[1].url, "--batch", "25", "--concurrency", "1"
    )
    assert code == 0, err
    assert same(results(output), reference[:-1])
    assert pair[1].gate.requests == [(25, SEED), (25, SEED), (15, SEED + 25)]


def test_an_answer_cut_short_is_sent_again_from_its_first_missing_item(
    pair: list[Replica],
    recording: Path,
    reference: list[dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    pair[0].gate.cut, pair[0].gate.cut_after = 1, 4
    output = tmp_path / "out.csv"
    code, summary, err = score(
        capsys, recording, output, "--server", pair[0].url, "--batch", "20", "--concurrency", "1"
    )
    assert code == 0, err
    assert same(summary, reference[-1]["summary"])
    # 20 items, cut after some of them, the rest of that piece, then the second piece
    first, *rest = pair[0].gate.requests
    assert first == (20, SEED)
    assert rest == [(16, SEED + 4), (20, SEED + 20)]
    with output.open() as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["index"]) for r in rows] == list(range(N))
    assert same([float(r["ood_score"]) for r in rows], [r["ood_score"] for r in reference[:-1]])


def test_a_replica_that_drains_mid_answer_has_its_unanswered_items_scored_elsewhere(
    pair: list[Replica],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    toy_repository: Path,
) -> None:
    # A replica of its own, draining once it has sent its first lines: its items not yet
    # computed come back UNAVAILABLE (the server computes a body a few hundred at a time, so
    # a long one is still being computed), as on SIGTERM; new requests get 503.
    items = 1500
    recording = tmp_path / "long.jsonl"
    recording.write_text("".join(json.dumps(json_observation(i)) + "\n" for i in range(items)))
    reference = score_directly(pair[1], recording)
    pair[1].gate.reset()
    draining = start_replica(toy_repository)
    try:
        draining.gate.drain_after = 1
        output = tmp_path / "out.jsonl"
        code, summary, err = score(
            capsys, recording, output, "--server", f"{draining.url},{pair[1].url}",
            "--batch", str(items), "--concurrency", "1",
        )  # fmt: skip
        assert code == 0, err
        assert same(results(output), reference[:-1]) and same(summary, reference[-1]["summary"])
        assert draining.gate.requests[0] == (items, SEED)
        # What it left is asked of the other one, from its first item not answered. The server
        # computes a body a few chunks ahead of what it has sent, so on a loaded machine the
        # drain can come after every item was computed: then nothing is left to ask, and the
        # output above (every item once, in order) is all there is to check.
        if pair[1].gate.requests:
            ((rest, seed),) = pair[1].gate.requests
            assert 0 < rest < items and seed == SEED + items - rest, pair[1].gate.requests
    finally:
        draining.stop()


@pytest.mark.parametrize("suffix", [".jsonl", ".csv", ".parquet"])
def test_resume_scores_only_what_the_output_does_not_hold(
    pair: list[Replica],
    recording: Path,
    reference: list[dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    suffix: str,
) -> None:
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    done = 13
    output = tmp_path / f"out{suffix}"
    # what an interrupted run leaves: the first items, then a torn line
    writer = open_output(output)
    for item in reference[:done]:
        writer.write(item)
    writer.close(False)
    written = output.with_name(output.name + ".partial.jsonl") if suffix == ".parquet" else output
    with written.open("a") as handle:
        handle.write('{"index": 13, "nf')
    code, summary, err = score(
        capsys, recording, output, "--server", pair[0].url, "--batch", "10", "--resume"
    )
    assert code == 0, err
    assert same(summary, reference[-1]["summary"])  # over every item, those of before too
    assert sorted(pair[0].gate.requests) == [(7, SEED + 33), (10, SEED + 13), (10, SEED + 23)]
    if suffix == ".jsonl":
        assert same(results(output), reference[:-1])
    elif suffix == ".csv":
        with output.open() as handle:
            rows = list(csv.DictReader(handle))
        assert [int(r["index"]) for r in rows] == list(range(N))
        assert [int(r["nfe"]) for r in rows] == [r["nfe"] for r in reference[:-1]]
    else:
        import pyarrow.parquet as pq

        rows = pq.read_table(output).to_pylist()
        assert same([r["ood_score"] for r in rows], [r["ood_score"] for r in reference[:-1]])
        assert not written.exists()
    # a finished job resumed: nothing is sent, the summary is printed again
    pair[0].gate.reset()
    code, again, err = score(capsys, recording, output, "--server", pair[0].url, "--resume")
    assert code == 0 and again == summary and pair[0].gate.requests == [], err


def test_resume_refuses_an_output_of_another_job(
    pair: list[Replica], recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    output = tmp_path / "out.jsonl"
    output.write_text(json.dumps({"index": 3, "nfe": 1}) + "\n")
    code, _, err = score(capsys, recording, output, "--server", pair[0].url, "--resume")
    assert code == 2 and "not item 0" in err and pair[0].gate.requests == []


def test_a_job_that_cannot_reach_any_replica_stops_with_its_prefix(
    pair: list[Replica], recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from server_harness import free_port

    output = tmp_path / "out.jsonl"
    code, _, err = score(
        capsys, recording, output, "--server", f"http://127.0.0.1:{free_port()}",
        "--retry-for", "0.5",
    )  # fmt: skip
    assert code == 2 and "127.0.0.1" in err, err
    assert output.read_text() == ""


# --- the pieces of every input format ------------------------------------------------------


def _items(body: bytes, content_type: str) -> list[dict[str, Any]]:
    """A piece's body decoded back into observation maps (lists for arrays)."""
    if content_type == "application/x-ndjson":
        return [json.loads(line) for line in body.splitlines()]
    if content_type == "application/x-npz":
        with np.load(io.BytesIO(body)) as archive:
            columns = {k: archive[k] for k in archive.files}
    elif content_type == "application/vnd.apache.parquet":
        import pyarrow.parquet as pq

        columns = pq.read_table(io.BytesIO(body)).to_pydict()
    else:
        value = msgpack_numpy.unpackb(body)
        if isinstance(value, list):
            return [{k: np.asarray(v).tolist() for k, v in item.items()} for item in value]
        columns = value
    n = len(next(iter(columns.values())))
    return [{k: np.asarray(v[i]).tolist() for k, v in columns.items()} for i in range(n)]


@pytest.mark.parametrize("fmt", ["jsonl", "msgpack-list", "msgpack-map", "npz", "parquet"])
def test_every_format_is_cut_into_pieces_of_its_items(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(0)
    states = rng.normal(size=(23, 2)).astype(np.float32)
    prompts = [f"go to target {i % 3}" for i in range(23)]
    expected = [
        {"observation/state": s.tolist(), "prompt": p} for s, p in zip(states, prompts, strict=True)
    ]
    path = tmp_path / f"data.{fmt.split('-')[0]}"
    if fmt == "jsonl":
        path.write_text("\n\n".join(json.dumps(i) for i in expected))  # blank lines skipped
    elif fmt == "msgpack-list":
        items = [
            {"observation/state": s, "prompt": p} for s, p in zip(states, prompts, strict=True)
        ]
        path.write_bytes(msgpack_numpy.packb(items))
    elif fmt == "msgpack-map":
        path.write_bytes(msgpack_numpy.packb({"observation/state": states, "prompt": prompts}))
    elif fmt == "npz":
        np.savez(path, **{"observation/state": states, "prompt": np.array(prompts)})
    else:
        pa = pytest.importorskip("pyarrow")
        import pyarrow.parquet as pq

        table = pa.table({"observation/state": states.tolist(), "prompt": prompts})
        pq.write_table(table, path)
    source = read_input(path)
    assert source.total == 23
    pieces = list(source.pieces(2, 5))
    assert [(p.start, p.count) for p in pieces] == [(2, 5), (7, 5), (12, 5), (17, 5), (22, 1)]
    got = [item for p in pieces for item in _items(p.body(0)[0], p.content_type)]
    assert got == expected[2:]
    body, first = pieces[1].body(3)  # the rest of a piece cut short after 3 items
    assert first == 10 and _items(body, pieces[1].content_type) == expected[10:12]


def test_a_file_it_cannot_read_is_one_piece_sent_as_it_is(tmp_path: Path) -> None:
    path = tmp_path / "episode.npz"
    path.write_bytes(b"not a zip")
    source = read_input(path)
    (piece,) = source.pieces(0, 5)
    assert source.total is None and piece.count is None and piece.body(7) == (b"not a zip", 0)
    with pytest.raises(ValueError, match="unknown format"):
        read_input(tmp_path / "episode.txt")
