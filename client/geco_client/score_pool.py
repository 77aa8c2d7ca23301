"""Pieces of a scoring job in flight at once, over one URL or several, answered in order.

:class:`Replicas` is the set of server URLs (one may be a load balancer): a piece goes to the
URL with the fewest pieces in flight among those not resting. A URL rests after a failure:
for the ``Retry-After`` of a 503 that sent one, else for a backoff that doubles from
:data:`BACKOFF_S` to :data:`MAX_BACKOFF_S` and is forgotten on its next success.

:class:`ScorePool` runs ``concurrency`` pieces at a time on worker threads, one kept-alive
connection per worker and URL, and yields the job's result lines in item order. A piece is
done when its answer has all its items and the summary line after them. An answer cut short
(the replica went away, refused, timed out, or began answering ``UNAVAILABLE`` or
``RESOURCE_EXHAUSTED`` for its items as a draining server does) keeps the items it already
gave, and the rest of the piece is sent again, to another URL where there is one; so every
item is in the output exactly once. A piece gives up (the job fails, with what was answered
before it kept) after ``retry_for`` seconds without a new item; any other refusal (a bad
body, a wrong key, no such model) fails the job at once.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, TypeVar

from geco_client.errors import (
    ClientError,
    Overloaded,
    RequestTimeout,
    ServerError,
    ServerUnavailable,
)
from geco_client.score_input import Piece
from geco_client.score_session import ScoreSession

T = TypeVar("T")
BACKOFF_S = 0.25
MAX_BACKOFF_S = 4.0
#: Failures after which a piece is sent again (elsewhere where there is an elsewhere).
RETRYABLE = (ServerUnavailable, Overloaded, RequestTimeout)
#: Item error codes that say the replica, not the item, failed: the item is sent again.
RETRYABLE_ITEM_CODES = frozenset({"UNAVAILABLE", "RESOURCE_EXHAUSTED"})


@dataclass
class Replica:
    url: str
    in_flight: int = 0
    resting_until: float = 0.0
    backoff_s: float = BACKOFF_S
    pieces: int = 0  # pieces finished here
    failures: int = 0


class Replicas:
    """Server URLs, each with its pieces in flight and its rest after a failure."""

    def __init__(self, urls: Sequence[str]) -> None:
        if not urls:
            raise ValueError("at least one --server URL")
        self.all = [Replica(url) for url in dict.fromkeys(urls)]
        self._changed = threading.Condition()
        self._turn = 0

    def acquire(self, deadline: float) -> Replica:
        """The least busy URL not resting (waiting for one, up to ``deadline``)."""
        with self._changed:
            while True:
                now = time.monotonic()
                awake = [r for r in self.all if r.resting_until <= now]
                if awake:
                    self._turn += 1  # ties go round the list
                    n = len(self.all)
                    order = {id(r): (i - self._turn) % n for i, r in enumerate(self.all)}
                    replica = min(awake, key=lambda r: (r.in_flight, order[id(r)]))
                    replica.in_flight += 1
                    return replica
                if now >= deadline:
                    raise ServerUnavailable(
                        "no server answered: " + ", ".join(r.url for r in self.all)
                    )
                wake = min(min(r.resting_until for r in self.all), deadline)
                self._changed.wait(max(0.0, wake - now))

    def release(self, replica: Replica, failure: ClientError | None = None) -> None:
        with self._changed:
            replica.in_flight -= 1
            if failure is None:
                replica.backoff_s = BACKOFF_S
            else:
                replica.failures += 1
                rest = getattr(failure, "retry_after_s", None)
                if rest is None:
                    rest, replica.backoff_s = (
                        replica.backoff_s,
                        min(2 * replica.backoff_s, MAX_BACKOFF_S),
                    )
                replica.resting_until = time.monotonic() + rest
            self._changed.notify_all()


class _Cut(ServerUnavailable):
    """An answer that stopped owing items: the rest of the piece goes elsewhere."""


class ScorePool:
    """Workers that score pieces concurrently over :class:`Replicas` (see the module)."""

    def __init__(
        self,
        replicas: Replicas,
        session: Callable[[str], ScoreSession],
        concurrency: int,
        retry_for: float,
    ) -> None:
        if concurrency < 1:
            raise ValueError(f"--concurrency must be ≥ 1, got {concurrency}")
        self.replicas, self._session_for = replicas, session
        self.concurrency, self.retry_for = concurrency, retry_for
        self._local = threading.local()
        self.retries = 0

    def call(self, work: Callable[[ScoreSession], T], progress: Callable[[], int] = int) -> T:
        """``work(session)`` on some replica, again on another while it fails in a retryable
        way; ``progress()`` growing between tries restarts the ``retry_for`` clock."""
        mark, deadline = progress(), time.monotonic() + self.retry_for
        while True:
            replica = self.replicas.acquire(deadline)
            session = self._session(replica.url)
            try:
                result = work(session)
            except RETRYABLE as exc:
                session.close()  # its answer is half read, or the connection is gone
                self.replicas.release(replica, exc)
                self.retries += 1
                if progress() > mark:
                    mark, deadline = progress(), time.monotonic() + self.retry_for
                if time.monotonic() >= deadline:
                    raise
                continue
            except BaseException:
                session.close()
                self.replicas.release(replica)
                raise
            replica.pieces += 1
            self.replicas.release(replica)
            return result

    def score(
        self, pieces: Iterable[Piece], query: dict[str, Any], seed: int | None
    ) -> Iterator[dict[str, Any]]:
        """Every piece's result lines, the job's items in order (``index`` the job's)."""
        todo: queue.SimpleQueue[tuple[Piece, Future[list[dict[str, Any]]]] | None]
        todo = queue.SimpleQueue()

        def worker() -> None:
            while (job := todo.get()) is not None:
                piece, future = job
                if not future.set_running_or_notify_cancel():
                    continue
                try:
                    future.set_result(self._piece(piece, query, seed))
                except BaseException as exc:
                    future.set_exception(exc)

        # Daemon threads: an interrupted job exits without waiting on the answers in flight.
        threads = [threading.Thread(target=worker, daemon=True) for _ in range(self.concurrency)]
        for thread in threads:
            thread.start()
        window: collections.deque[Future[list[dict[str, Any]]]] = collections.deque()
        source = iter(pieces)
        try:
            # Twice the workers queued: a worker that finishes a piece ahead of the one in front
            # starts the next at once, and at most that many pieces' answers wait in memory.
            while True:
                while len(window) < 2 * self.concurrency:
                    piece = next(source, None)
                    if piece is None:
                        break
                    future: Future[list[dict[str, Any]]] = Future()
                    todo.put((piece, future))
                    window.append(future)
                if not window:
                    return
                yield from window.popleft().result()
        finally:
            for future in window:
                future.cancel()
            for _ in threads:
                todo.put(None)

    def _piece(self, piece: Piece, query: dict[str, Any], seed: int | None) -> list[dict[str, Any]]:
        done: list[dict[str, Any]] = []
        return self.call(lambda session: _answer(session, piece, done, query, seed), done.__len__)

    def _session(self, url: str) -> ScoreSession:
        sessions: dict[str, ScoreSession] = self._local.__dict__.setdefault("sessions", {})
        if url not in sessions:
            sessions[url] = self._session_for(url)
        return sessions[url]


def _answer(
    session: ScoreSession,
    piece: Piece,
    done: list[dict[str, Any]],
    query: dict[str, Any],
    seed: int | None,
) -> list[dict[str, Any]]:
    """One try at ``piece``: its answer's new items appended to ``done``; all of them once the
    summary line came. A :class:`_Cut` (retryable) where the answer stopped short."""
    body, first = piece.body(len(done))
    ask = {**piece.query, **query, "seed": None if seed is None else seed + first}
    summary = False
    for line in session.score(body, piece.content_type, ask):
        if "summary" in line:
            summary = True
            continue
        index = first + int(line["index"])
        expected = piece.start + len(done)
        if index < expected:
            continue  # an opaque piece sent again: this item was had
        if index != expected or summary:
            raise ServerError(f"{session.server}: answered item {index}, expected {expected}")
        error = line.get("error")
        if isinstance(error, dict) and error.get("code") in RETRYABLE_ITEM_CODES:
            raise _Cut(f"{session.server}: item {index}: {error.get('message')}")
        line["index"] = index
        done.append(line)
    if not summary:
        raise _Cut(f"{session.server}: the answer ended before its summary")
    if piece.count is not None and len(done) != piece.count:
        raise ServerError(f"{session.server}: answered {len(done)} of {piece.count} items")
    return done
