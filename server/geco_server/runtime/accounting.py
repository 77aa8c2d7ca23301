"""The one place a request is counted: ``geco_requests_total`` and its duration, exactly once.

Every transport opens a :class:`RequestCount` when a request reaches it — before the API key,
the body or frame, the size caps and the model are checked — and closes it when the answer
(or the refusal) is sent, so refusals before the data plane are counted as surely as answers::

    with service.count("http") as count:
        count.model = name        # once the model is known; "_unknown" until then
        ...

The outcome is read from how the block ends: ``ok`` when it returns, the ``ServerError``'s own
outcome when one escapes (``invalid``, ``unauthenticated``, ``overloaded``…), ``cancelled``
when the client went away, ``error`` for anything else. A block that answers an error in-band
(a WebSocket text frame, a stream's error message) says so with :meth:`RequestCount.refused`.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Container
from types import TracebackType

from geco_server.runtime.errors import ServerError
from geco_server.runtime.metrics import ServerMetrics

#: The ``model`` label of a request whose model is unknown or not yet known: clients must not
#: mint metric series with the names they send.
UNKNOWN_MODEL = "_unknown"


class RequestCount:
    def __init__(self, metrics: ServerMetrics, models: Container[str], transport: str) -> None:
        self._metrics = metrics
        self._models = models
        self.transport = transport
        self._model = UNKNOWN_MODEL
        self._outcome: str | None = None
        self._detached = False
        self._started = time.perf_counter()

    @property
    def model(self) -> str:
        return self._model

    @model.setter
    def model(self, name: str | None) -> None:
        self._model = name if name is not None and name in self._models else UNKNOWN_MODEL

    def refused(self, error: ServerError) -> None:
        """The request was answered with ``error`` in-band; count that outcome."""
        self._outcome = error.outcome

    def detach(self) -> RequestCount:
        """Hand the count to whoever finishes the answer (a streamed body).

        This block then records nothing when it returns normally (an error escaping it still
        counts); the returned count, the same request with the same start time, is closed by
        the code that sends the rest of the answer.
        """
        self._detached = True
        other = RequestCount(self._metrics, self._models, self.transport)
        other._model, other._started = self._model, self._started
        return other

    def __enter__(self) -> RequestCount:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if error is None and self._detached:
            return
        if isinstance(error, ServerError):
            outcome = error.outcome
        elif isinstance(error, asyncio.CancelledError | GeneratorExit):
            outcome = "cancelled"
        elif error is not None:
            outcome = "error"
        else:
            outcome = self._outcome or "ok"
        self._metrics.observe_request(
            self._model, self.transport, outcome, time.perf_counter() - self._started
        )
