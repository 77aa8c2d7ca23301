"""ServerMetrics: the names, labels and buckets it promises, read back from render()."""

from __future__ import annotations

import math

import pytest
from prometheus_client.parser import text_string_to_metric_families

from geco_server.runtime.metrics import OUTCOMES, ServerMetrics, nfe_buckets


def samples(metrics: ServerMetrics) -> dict[tuple[str, frozenset], float]:
    """Every sample of the exposition text, keyed by (sample name, label items)."""
    text, _ = metrics.render()
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in text_string_to_metric_families(text.decode())
        for s in family.samples
    }


def value(metrics: ServerMetrics, name: str, **labels: str) -> float:
    return samples(metrics)[(name, frozenset(labels.items()))]


def test_render_is_prometheus_text() -> None:
    text, content_type = ServerMetrics().render()
    assert isinstance(text, bytes)
    assert content_type.startswith("text/plain")


def test_all_metric_families_are_registered_with_the_documented_types() -> None:
    metrics = ServerMetrics()
    text, _ = metrics.render()
    families = {f.name: f.type for f in text_string_to_metric_families(text.decode())}
    assert families == {
        "geco_requests": "counter",
        "geco_request_duration_seconds": "histogram",
        "geco_queue_duration_seconds": "histogram",
        "geco_compute_duration_seconds": "histogram",
        "geco_nfe": "histogram",
        "geco_ood_score": "histogram",
        "geco_ood_flags": "counter",
        "geco_batch_size": "histogram",
        "geco_batch_size_by_class": "histogram",
        "geco_queue_depth": "gauge",
        "geco_queue_depth_by_class": "gauge",
        "geco_batch_items": "counter",
        "geco_queue_capacity": "gauge",
        "geco_budget_exhausted": "counter",
        "geco_model_info": "gauge",
        "geco_ood_false_alarm_rate": "gauge",
    }


def test_observe_request_counts_by_outcome_and_times_sub_millisecond() -> None:
    metrics = ServerMetrics()
    for outcome in OUTCOMES:
        metrics.observe_request("toy", "websocket", outcome, 0.0003)
    metrics.observe_request("toy", "websocket", "ok", 0.02)
    metrics.observe_request("toy", "grpc", "ok", 0.00005)
    req = "geco_requests_total"
    assert value(metrics, req, model="toy", transport="websocket", outcome="ok") == 2
    assert value(metrics, req, model="toy", transport="websocket", outcome="deadline") == 1
    assert value(metrics, req, model="toy", transport="grpc", outcome="ok") == 1
    hist = "geco_request_duration_seconds_bucket"
    ws = {"model": "toy", "transport": "websocket"}
    assert value(metrics, hist, le="0.00025", **ws) == 0
    assert value(metrics, hist, le="0.0005", **ws) == len(OUTCOMES)
    assert value(metrics, hist, le="+Inf", **ws) == len(OUTCOMES) + 1
    assert value(metrics, hist, le="0.0001", model="toy", transport="grpc") == 1
    assert value(metrics, "geco_request_duration_seconds_count", **ws) == len(OUTCOMES) + 1


def test_unknown_outcome_is_refused() -> None:
    with pytest.raises(ValueError, match="outcome must be one of"):
        ServerMetrics().observe_request("toy", "http", "teapot", 0.1)


def test_observe_result_feeds_nfe_ood_queue_and_compute() -> None:
    metrics = ServerMetrics()
    metrics.observe_result(
        "toy", 4, ood_score=0.3, ood=False, queue_seconds=1e-4, compute_seconds=0.004
    )
    metrics.observe_result(
        "toy", 9, ood_score=7.0, ood=True, queue_seconds=0.002, compute_seconds=0.02
    )
    assert value(metrics, "geco_ood_flags_total", model="toy") == 1
    assert value(metrics, "geco_ood_score_bucket", model="toy", le="0.5") == 1
    assert value(metrics, "geco_ood_score_bucket", model="toy", le="10.0") == 2
    assert value(metrics, "geco_ood_score_sum", model="toy") == pytest.approx(7.3)
    assert value(metrics, "geco_queue_duration_seconds_bucket", model="toy", le="0.0001") == 1
    assert value(metrics, "geco_compute_duration_seconds_bucket", model="toy", le="0.005") == 1
    assert value(metrics, "geco_compute_duration_seconds_count", model="toy") == 2
    assert value(metrics, "geco_nfe_sum", model="toy", start="cold") == 13


def test_nan_ood_score_does_not_poison_the_histogram() -> None:
    metrics = ServerMetrics()
    metrics.observe_result("toy", 3, math.nan, True, 0.0, 0.0)
    assert value(metrics, "geco_ood_flags_total", model="toy") == 1
    assert value(metrics, "geco_nfe_count", model="toy", start="cold") == 1
    assert ("geco_ood_score_sum", frozenset({("model", "toy")})) not in samples(metrics)


def test_nfe_histogram_counts_each_integer_exactly() -> None:
    metrics = ServerMetrics(max_nfe=64)
    observed = [1, 3, 3, 7, 30, 31, 64]
    for nfe in observed:
        metrics.observe_result("toy", nfe, 0.1, False, 0.0, 0.0)
    for edge in range(1, 33):
        want = sum(n <= edge for n in observed)
        assert (
            value(metrics, "geco_nfe_bucket", model="toy", start="cold", le=f"{edge}.0") == want
        ), edge
    assert value(metrics, "geco_nfe_bucket", model="toy", start="cold", le="2.0") == 1
    assert value(metrics, "geco_nfe_bucket", model="toy", start="cold", le="3.0") == 3
    assert value(metrics, "geco_nfe_bucket", model="toy", start="cold", le="56.0") == 6
    assert value(metrics, "geco_nfe_bucket", model="toy", start="cold", le="64.0") == 7
    assert value(metrics, "geco_nfe_bucket", model="toy", start="cold", le="+Inf") == 7
    assert value(metrics, "geco_nfe_count", model="toy", start="cold") == 7


@pytest.mark.parametrize(
    ("max_nfe", "tail"),
    [
        (5, (5.0,)),  # fewer than 32 steps: every integer, nothing more
        (32, (32.0,)),
        (64, (32.0, 40.0, 48.0, 56.0, 64.0)),
        (100, (56.0, 64.0, 100.0)),  # the last edge is always max_nfe itself
        (512, (64.0, 128.0, 256.0, 512.0)),
    ],
)
def test_nfe_buckets(max_nfe: int, tail: tuple[float, ...]) -> None:
    edges = nfe_buckets(max_nfe)
    assert edges[: min(32, max_nfe)] == tuple(float(i) for i in range(1, min(32, max_nfe) + 1))
    assert edges[-len(tail) :] == tail
    assert list(edges) == sorted(set(edges))


def test_nfe_buckets_refuse_nonpositive_max() -> None:
    with pytest.raises(ValueError, match="max_nfe"):
        nfe_buckets(0)


def test_batch_size_and_queue_depth() -> None:
    metrics = ServerMetrics()
    for rows in (1, 3, 8, 300):
        metrics.observe_batch("toy", rows)
    metrics.set_queue_depth("toy", 5)
    metrics.set_queue_depth("toy", 2)
    assert value(metrics, "geco_batch_size_bucket", model="toy", le="1.0") == 1
    assert value(metrics, "geco_batch_size_bucket", model="toy", le="4.0") == 2
    assert value(metrics, "geco_batch_size_bucket", model="toy", le="256.0") == 3
    assert value(metrics, "geco_batch_size_bucket", model="toy", le="+Inf") == 4
    assert value(metrics, "geco_queue_depth", model="toy") == 2


def test_model_info_is_one_and_a_reload_replaces_the_old_series() -> None:
    metrics = ServerMetrics()
    metrics.set_model_info("toy", "v1", "geco")
    metrics.set_model_info("other", "v1", "rectified_flow")
    metrics.set_model_info("toy", "v2", "geco")
    info = {
        dict(labels)["model"]: dict(labels)
        for (name, labels), v in samples(metrics).items()
        if name == "geco_model_info" and v == 1
    }
    assert info == {
        "toy": {"model": "toy", "version": "v2", "objective": "geco"},
        "other": {"model": "other", "version": "v1", "objective": "rectified_flow"},
    }


def test_instances_have_independent_registries() -> None:
    first, second = ServerMetrics(), ServerMetrics()
    first.observe_batch("toy", 2)
    assert value(first, "geco_batch_size_count", model="toy") == 1
    assert ("geco_batch_size_count", frozenset({("model", "toy")})) not in samples(second)


def test_budget_exhausted_counts_only_flagged_answers_and_capacity_is_published() -> None:
    metrics = ServerMetrics()
    metrics.set_queue_capacity("toy", 48)
    metrics.observe_result("toy", 30, 2.0, False, 0.0, 0.01, budget_exhausted=True)
    metrics.observe_result("toy", 4, 0.1, False, 0.0, 0.01)
    metrics.observe_result("toy", 30, 2.0, False, 0.0, 0.01, budget_exhausted=True)
    assert value(metrics, "geco_budget_exhausted_total", model="toy") == 2
    assert value(metrics, "geco_nfe_count", model="toy", start="cold") == 3
    assert value(metrics, "geco_queue_capacity", model="toy") == 48


def test_nfe_is_counted_by_start_kind() -> None:
    metrics = ServerMetrics()
    metrics.observe_result("toy", 7, 0.1, False, 0.0, 0.0)
    metrics.observe_result("toy", 2, 0.1, False, 0.0, 0.0, warm=True)
    metrics.observe_result("toy", 1, 0.1, False, 0.0, 0.0, warm=True)
    assert value(metrics, "geco_nfe_count", model="toy", start="cold") == 1
    assert value(metrics, "geco_nfe_sum", model="toy", start="cold") == 7
    assert value(metrics, "geco_nfe_count", model="toy", start="warm") == 2
    assert value(metrics, "geco_nfe_sum", model="toy", start="warm") == 3
