"""Prometheus metrics for the server, all named ``geco_*``.

One :class:`ServerMetrics` owns its own ``CollectorRegistry`` rather than the process-global
default, so tests (and several servers in one process) never collide on metric names.

===================================  =========  ===============================================
metric                               type       labels
===================================  =========  ===============================================
``geco_requests_total``              counter    model, transport, outcome
``geco_request_duration_seconds``    histogram  model, transport   (end to end, every outcome)
``geco_queue_duration_seconds``      histogram  model              (submit → compute start)
``geco_compute_duration_seconds``    histogram  model              (the request's batch compute)
``geco_nfe``                         histogram  model, start       (field evaluations used; start
                                                                    ``cold`` or ``warm``)
``geco_ood_score``                   histogram  model
``geco_ood_flags_total``             counter    model              (responses with ``ood=True``)
``geco_budget_exhausted_total``      counter    model              (GeCO: K_max, unconverged)
``geco_batch_size``                  histogram  model              (rows per scheduler step)
``geco_batch_size_by_class``         histogram  model, class       (rows per step of one class)
``geco_queue_depth``                 gauge      model              (live calls waiting)
``geco_queue_depth_by_class``        gauge      model, class       (live calls / batch items
                                                                    waiting)
``geco_batch_items_total``           counter    model              (batch items answered)
``geco_queue_capacity``              gauge      model              (``--max-queue-size``)
``geco_model_info``                  gauge      model, version, objective   (always 1)
``geco_ood_false_alarm_rate``        gauge      model              (the ``ood`` flag's calibrated
                                                                    per-call rate on ID traffic)
===================================  =========  ===============================================

``class`` is the scheduler's work class (:data:`WORK_CLASSES`): ``live`` for every transport's
infer, ``batch`` for ``/score`` items. A step computes one class, so ``geco_batch_size`` counts
every step and ``geco_batch_size_by_class`` splits the same steps. ``geco_queue_depth`` is the
live queue, the one ``geco_queue_capacity`` bounds. A batch item's NFE, OOD score and flag
count in ``geco_nfe``, ``geco_ood_score`` and ``geco_ood_flags_total`` like a live answer's;
the queue and compute histograms are live calls' only.

Label values are bounded: ``outcome`` is one of :data:`OUTCOMES`; ``model`` must be a model the
server serves — for a request naming an unknown model pass a fixed placeholder, never the
client's string, or any client could grow the series without bound.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

__all__ = [
    "BATCH_SIZE_BUCKETS",
    "LATENCY_BUCKETS",
    "OOD_SCORE_BUCKETS",
    "OUTCOMES",
    "WORK_CLASSES",
    "ServerMetrics",
    "nfe_buckets",
]

#: Request outcomes: one per ``ServerError`` class (``runtime/errors.py``), and ``cancelled``
#: for a client that went away before its answer (``runtime/accounting.py`` decides which).
OUTCOMES = (
    "ok",
    "cancelled",
    "invalid",
    "not_found",
    "unauthenticated",
    "overloaded",
    "unavailable",
    "deadline",
    "error",
)

#: The scheduler's classes of work (``runtime/jobs.WORK_CLASSES``), the ``class`` label.
WORK_CLASSES = ("live", "batch")

#: Seconds. Sub-millisecond at the bottom: a small MLP policy answers in well under 1 ms.
LATENCY_BUCKETS = (
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025,
    0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)  # fmt: skip
#: OOD scores are field norms ‖f(a_K, s)‖₂: log-spaced 1-2-5 steps from 0.01 to 100.
#: Field norms are ≥ 0. A contrast score (``ood.contrast``, in ID standard deviations) may be
#: negative: those land in the lowest bucket. No bucket lies below 0, because a histogram with
#: negative buckets has no ``_sum`` in the exposition format (and dashboards read the mean).
OOD_SCORE_BUCKETS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
BATCH_SIZE_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


def _work(work: str) -> str:
    if work not in WORK_CLASSES:
        raise ValueError(f"work class must be one of {WORK_CLASSES}, got {work!r}")
    return work


def nfe_buckets(max_nfe: int) -> tuple[float, ...]:
    """Every integer 1..min(32, max_nfe), then steps of 8 to 64, then doubling, ending at max_nfe.

    NFE is an integer, so an integer bucket edge makes each count exact in ``le`` terms.
    """
    if max_nfe < 1:
        raise ValueError(f"max_nfe must be >= 1, got {max_nfe}")
    edges = list(range(1, min(32, max_nfe) + 1))
    edge = 32
    while edge < max_nfe:
        edge = edge + 8 if edge < 64 else edge * 2
        edges.append(min(edge, max_nfe))
    return tuple(float(e) for e in edges)


class ServerMetrics:
    """The server's metrics, in a registry of their own; :meth:`render` is ``/metrics``."""

    def __init__(self, max_nfe: int = 64) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        reg = self.registry
        self.requests = Counter(
            "geco_requests_total",
            "Requests answered, by model, transport and outcome.",
            ("model", "transport", "outcome"),
            registry=reg,
        )
        self.request_seconds = Histogram(
            "geco_request_duration_seconds",
            "End-to-end request time in the server, decode to encode.",
            ("model", "transport"),
            buckets=LATENCY_BUCKETS,
            registry=reg,
        )
        self.queue_seconds = Histogram(
            "geco_queue_duration_seconds",
            "Time a request waited in the scheduler queue before its first compute step.",
            ("model",),
            buckets=LATENCY_BUCKETS,
            registry=reg,
        )
        self.compute_seconds = Histogram(
            "geco_compute_duration_seconds",
            "Compute time of a request, first step to last, in its batch.",
            ("model",),
            buckets=LATENCY_BUCKETS,
            registry=reg,
        )
        self.nfe = Histogram(
            "geco_nfe",
            "Field evaluations a request used before early exit or the step limit, by start kind "
            "(cold: from noise; warm: from the robot's prev_actions).",
            ("model", "start"),
            buckets=nfe_buckets(max_nfe),
            registry=reg,
        )
        self.ood_score = Histogram(
            "geco_ood_score",
            "OOD score of each answered request (the final field norm, or the model's contrast "
            "score in ID standard deviations).",
            ("model",),
            buckets=OOD_SCORE_BUCKETS,
            registry=reg,
        )
        self.ood_flags = Counter(
            "geco_ood_flags_total",
            "Requests answered with ood=True.",
            ("model",),
            registry=reg,
        )
        self.batch_size = Histogram(
            "geco_batch_size",
            "Rows in each batched compute step.",
            ("model",),
            buckets=BATCH_SIZE_BUCKETS,
            registry=reg,
        )
        self.batch_size_by_class = Histogram(
            "geco_batch_size_by_class",
            "Rows in each compute step, by work class (live: infer calls; batch: /score items).",
            ("model", "class"),
            buckets=BATCH_SIZE_BUCKETS,
            registry=reg,
        )
        self.queue_depth = Gauge(
            "geco_queue_depth",
            "Live requests waiting in the scheduler queue.",
            ("model",),
            registry=reg,
        )
        self.queue_depth_by_class = Gauge(
            "geco_queue_depth_by_class",
            "Work waiting in the scheduler, by class (live: requests; batch: /score items).",
            ("model", "class"),
            registry=reg,
        )
        self.batch_items = Counter(
            "geco_batch_items_total",
            "Batch (/score) items answered.",
            ("model",),
            registry=reg,
        )
        self.queue_capacity = Gauge(
            "geco_queue_capacity",
            "Requests the scheduler queue holds before refusing (--max-queue-size).",
            ("model",),
            registry=reg,
        )
        self.budget_exhausted = Counter(
            "geco_budget_exhausted_total",
            "GeCO answers whose optimisation used its whole step budget without converging.",
            ("model",),
            registry=reg,
        )
        self.model_info = Gauge(
            "geco_model_info",
            "Served model; always 1, the labels carry the information.",
            ("model", "version", "objective"),
            registry=reg,
        )
        self.ood_false_alarm_rate = Gauge(
            "geco_ood_false_alarm_rate",
            "The ood flag's calibrated per-call false-alarm rate on in-distribution traffic "
            "(1 - its calibration quantile); absent for an uncalibrated model.",
            ("model",),
            registry=reg,
        )
        self._info_labels: dict[str, tuple[str, str, str]] = {}
        # Labelled children by (metric, labels): ``labels()`` validates and locks on every call,
        # a dict hit does not. These series are never removed, so the cache never goes stale.
        self._children: dict[tuple[object, tuple[str, ...]], Any] = {}

    def _child(self, metric: Any, *labels: str) -> Any:
        key = (metric, labels)
        child = self._children.get(key)
        if child is None:
            child = self._children[key] = metric.labels(*labels)
        return child

    def observe_request(self, model: str, transport: str, outcome: str, seconds: float) -> None:
        """Count one finished request (any outcome) and its end-to-end duration."""
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
        self._child(self.requests, model, transport, outcome).inc()
        self._child(self.request_seconds, model, transport).observe(seconds)

    def observe_result(
        self,
        model: str,
        nfe: int,
        ood_score: float,
        ood: bool,
        queue_seconds: float,
        compute_seconds: float,
        budget_exhausted: bool = False,
        warm: bool = False,
    ) -> None:
        """Record one computed answer: its NFE, OOD score and flag, whether it ran out of steps
        without converging (GeCO only), queue and compute time."""
        self._child(self.nfe, model, "warm" if warm else "cold").observe(nfe)
        if budget_exhausted:
            self._child(self.budget_exhausted, model).inc()
        # A NaN would poison the histogram's _sum forever; the flag still counts.
        if math.isfinite(ood_score):
            self._child(self.ood_score, model).observe(ood_score)
        if ood:
            self._child(self.ood_flags, model).inc()
        self._child(self.queue_seconds, model).observe(queue_seconds)
        self._child(self.compute_seconds, model).observe(compute_seconds)

    def observe_batch(self, model: str, rows: int) -> None:
        """Record the number of rows in one batched compute step."""
        self._child(self.batch_size, model).observe(rows)

    def observe_class_batch(self, model: str, work: str, rows: int) -> None:
        """Record the rows of one compute step of class ``work``."""
        self._child(self.batch_size_by_class, model, _work(work)).observe(rows)

    def set_class_queue_depth(self, model: str, work: str, n: int) -> None:
        """Set the work of class ``work`` waiting for ``model``."""
        self._child(self.queue_depth_by_class, model, _work(work)).set(n)

    def observe_batch_items(
        self, model: str, items: Iterable[tuple[int, float, bool, bool, bool]]
    ) -> None:
        """Record answered batch items, each (nfe, ood_score, ood, budget_exhausted, warm):
        their NFE, OOD score and flag, as live answers are, and their count."""
        cold, warm = self._child(self.nfe, model, "cold"), self._child(self.nfe, model, "warm")
        scores, flags = self._child(self.ood_score, model), self._child(self.ood_flags, model)
        exhausted = self._child(self.budget_exhausted, model)
        count = 0
        for nfe, score, ood, out_of_budget, is_warm in items:
            count += 1
            (warm if is_warm else cold).observe(nfe)
            if math.isfinite(score):
                scores.observe(score)
            if ood:
                flags.inc()
            if out_of_budget:
                exhausted.inc()
        self._child(self.batch_items, model).inc(count)

    def set_queue_depth(self, model: str, n: int) -> None:
        """Set the number of requests waiting for ``model``."""
        self._child(self.queue_depth, model).set(n)

    def set_queue_capacity(self, model: str, n: int) -> None:
        """Publish the queue size at which ``model``'s scheduler refuses new requests; its
        per-class queue and step series and its batch-item count exist from then on, at 0."""
        self._child(self.queue_capacity, model).set(n)
        for work in WORK_CLASSES:
            self._child(self.queue_depth_by_class, model, work).set(0)
            self._child(self.batch_size_by_class, model, work)
        self._child(self.batch_items, model)

    def set_model_info(self, model: str, version: str, objective: str) -> None:
        """Publish ``model``'s version and objective; a reload replaces the previous series."""
        labels = (model, version, objective)
        previous = self._info_labels.get(model)
        if previous is not None and previous != labels:
            self.model_info.remove(*previous)
        self.model_info.labels(*labels).set(1)
        self._info_labels[model] = labels

    def set_ood_false_alarm_rate(self, model: str, rate: float | None) -> None:
        if rate is not None:
            self.ood_false_alarm_rate.labels(model).set(rate)

    def render(self) -> tuple[bytes, str]:
        """The exposition text and its content type, for the ``/metrics`` response."""
        return generate_latest(self.registry), CONTENT_TYPE_LATEST
