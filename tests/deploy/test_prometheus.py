"""deploy/prometheus and deploy/grafana against a real Prometheus scraping a real server.

``promtool`` checks the shipped config and rules; then Prometheus, started with them (target
rewritten to the test server, intervals shortened), answers the PromQL an operator relies on,
and EVERY expression of the Grafana dashboard and the alert rules evaluates without error and
names only metrics (and labels) the server exports, so a renamed metric fails here.
"""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Mapping

import pytest
from server_harness import wait_for

from geco_server.runtime.metrics import OUTCOMES

from .processes import Server
from .prometheus import Prometheus, PromQLError
from .promql import (
    PROMETHEUS_SERIES,
    TARGET_LABELS,
    dashboard_queries,
    grouping_labels,
    label_matchers,
    metric_families,
    metric_names,
    recorded_names,
    rule_expressions,
    sample_labels,
    series_names,
    substitute_grafana,
)
from .shipped import DASHBOARD, PROMETHEUS_CONFIG, PROMETHEUS_DIR
from .traffic import Traffic

RULE_FILES = [PROMETHEUS_DIR / name for name in ("alerts.yml",)]
RULES_WAIT_S = 20.0


def _dashboard() -> dict:
    return json.loads(DASHBOARD.read_text())


def _all_expressions() -> list[tuple[str, str]]:
    exprs = [
        (f"dashboard {where}", substitute_grafana(e))
        for where, e in dashboard_queries(_dashboard())
    ]
    for path in RULE_FILES:
        exprs += [(f"{path.name} {name}", expr) for name, expr in rule_expressions(path)]
    return exprs


def _value(sample: Mapping) -> float:
    return float(sample["value"][1])


# --- static checks ---------------------------------------------------------------------------


def test_promtool_check_config(promtool: str) -> None:
    done = subprocess.run(
        [promtool, "check", "config", str(PROMETHEUS_CONFIG)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert "SUCCESS" in done.stdout + done.stderr


def test_promtool_check_rules(promtool: str) -> None:
    done = subprocess.run(
        [promtool, "check", "rules", *map(str, RULE_FILES)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_shipped_rules_cover_every_required_alert() -> None:
    alerts = {name for name, _ in rule_expressions(PROMETHEUS_DIR / "alerts.yml")}
    # high p99 latency, OOD rate spike, queue saturation (and shedding), NFE at budget, down
    assert {
        "GecoHighP99Latency",
        "GecoOODRateSpike",
        "GecoQueueSaturated",
        "GecoRequestsShed",
        "GecoNFEAtBudget",
        "GecoServerDown",
    } <= alerts


def test_dashboard_has_the_required_panels() -> None:
    dashboard = _dashboard()
    panels = [p for p in dashboard["panels"] if p["type"] != "row"]
    ids = [p["id"] for p in dashboard["panels"]]
    assert len(ids) == len(set(ids)), "panel ids must be unique"
    for panel in panels:
        assert panel["datasource"]["uid"] == "${datasource}", panel["title"]
        assert {"h", "w", "x", "y"} <= set(panel["gridPos"]), panel["title"]
    exprs = {p["title"]: " ".join(t["expr"] for t in p["targets"]) for p in panels}
    heatmaps = {p["title"]: p for p in panels if p["type"] == "heatmap"}

    def some(predicate) -> bool:
        return any(predicate(title, expr) for title, expr in exprs.items())

    assert some(lambda t, e: "by (transport)" in e and "geco_requests_total" in e)
    assert some(
        lambda t, e: all(
            f"histogram_quantile({q}" in e and "geco_request_duration_seconds_bucket" in e
            for q in ("0.5", "0.9", "0.99")
        )
    )
    assert any(
        "geco_nfe_bucket" in " ".join(t["expr"] for t in p["targets"]) for p in heatmaps.values()
    )
    assert some(lambda t, e: "geco_nfe_sum" in e and "geco_nfe_count" in e)  # NFE mean
    assert any(
        "geco_ood_score_bucket" in " ".join(t["expr"] for t in p["targets"])
        for p in heatmaps.values()
    )
    assert some(lambda t, e: "geco_ood_flags_total" in e)
    assert some(lambda t, e: "geco_batch_size" in e)
    assert some(lambda t, e: "geco_queue_depth" in e)
    for panel in heatmaps.values():
        assert all(t.get("format") == "heatmap" for t in panel["targets"]), panel["title"]


# --- metric names ------------------------------------------------------------------------------


def reference_problems(expr: str, exposition: str, recorded: Mapping[str, set[str]]) -> list[str]:
    """What in ``expr`` the server's /metrics page does not have: unknown metric names, label
    names a metric does not carry, and ``outcome`` values that are not outcomes."""
    families = metric_families(exposition)
    known = series_names(families) | PROMETHEUS_SERIES
    seen_labels = sample_labels(exposition)
    problems = []
    names = metric_names(expr)
    for name in sorted(names - known - set(recorded)):
        problems.append(f"unknown metric {name}")

    def labels_of(name: str) -> set[str]:
        if name in recorded:
            return recorded[name] | TARGET_LABELS
        extra = {"le"} if name.endswith("_bucket") else set()
        return seen_labels.get(name, set()) | TARGET_LABELS | extra

    for metric, label, _, value in label_matchers(expr):
        if metric in known | set(recorded) and label not in labels_of(metric):
            problems.append(f"{metric} has no label {label}")
        if label == "outcome" and not set(value.split("|")) <= set(OUTCOMES):
            problems.append(f"outcome {value!r} is not one of {OUTCOMES}")
    available = set().union(*(labels_of(n) for n in names)) if names else set()
    for label in sorted(grouping_labels(expr) - available):
        problems.append(f"grouping by {label}, which none of {sorted(names)} carries")
    return problems


def _recorded_labels() -> dict[str, set[str]]:
    recorded = {}
    for path in RULE_FILES:
        for name, expr in rule_expressions(path):
            if name in recorded_names([path]):
                recorded[name] = grouping_labels(expr) - {"le"}
    return recorded


def test_metric_name_parser() -> None:
    expr = (
        "histogram_quantile(0.99, sum by (model, le) (rate(geco_request_duration_seconds_bucket"
        '{transport!="http_score"}[5m]))) > 1e3 and on (model) geco:x offset 5m'
    )
    assert metric_names(expr) == {"geco_request_duration_seconds_bucket", "geco:x"}
    assert metric_names('up{job="geco-serve"} == 0 or absent(up{job="geco-serve"})') == {"up"}
    assert grouping_labels(expr) == {"model", "le"}
    assert label_matchers(expr) == [
        ("geco_request_duration_seconds_bucket", "transport", "!=", "http_score")
    ]


def test_a_renamed_metric_or_label_is_caught() -> None:
    page = (
        "# TYPE geco_nfe histogram\n"
        'geco_nfe_bucket{le="1.0",model="m"} 1.0\ngeco_nfe_count{model="m"} 1.0\n'
        "# TYPE geco_requests_total counter\n"
        'geco_requests_total{model="m",transport="http",outcome="ok"} 1.0\n'
    )
    assert reference_problems("sum by (model) (rate(geco_nfe_count[5m]))", page, {}) == []
    assert reference_problems("rate(geco_nfe_evals_count[5m])", page, {}) == [
        "unknown metric geco_nfe_evals_count"
    ]
    assert reference_problems('rate(geco_nfe_count{transport="ws"}[5m])', page, {}) == [
        "geco_nfe_count has no label transport"
    ]
    assert reference_problems('geco_requests_total{outcome="busy"}', page, {})
    assert reference_problems("sum by (pod) (geco_requests_total)", page, {})


@pytest.mark.slow
def test_every_expression_names_only_exported_metrics(server: Server, traffic: Traffic) -> None:
    exposition = server.metrics_text()
    recorded = _recorded_labels()
    problems = [
        f"{where}: {problem}"
        for where, expr in _all_expressions()
        for problem in reference_problems(expr, exposition, recorded)
    ]
    assert not problems, "\n".join(problems)
    # and the names are the documented geco_* families
    families = metric_families(exposition)
    for name in (
        "geco_requests_total", "geco_request_duration_seconds", "geco_queue_duration_seconds",
        "geco_compute_duration_seconds", "geco_nfe", "geco_ood_score", "geco_ood_flags_total",
        "geco_batch_size", "geco_queue_depth", "geco_model_info",
    ):  # fmt: skip
        assert name in families, name


# --- a real Prometheus -------------------------------------------------------------------------


@pytest.mark.slow
def test_prometheus_scrapes_the_server(
    prometheus: Prometheus, server: Server, traffic: Traffic
) -> None:
    targets = prometheus.api("targets")["activeTargets"]
    health = {
        t["labels"]["instance"]: t["health"] for t in targets if t["labels"]["job"] == "geco-serve"
    }
    assert health[f"127.0.0.1:{server.http_port}"] == "up", targets
    assert list(health.values()).count("down") == 1, targets  # the dead target


@pytest.mark.slow
def test_request_rate_by_transport(prometheus: Prometheus, traffic: Traffic) -> None:
    result = prometheus.query("sum by (transport) (rate(geco_requests_total[1m]))")
    rates = {r["metric"]["transport"]: _value(r) for r in result}
    for transport in traffic.sent:
        assert rates.get(transport, 0) > 0, (transport, rates)


@pytest.mark.slow
def test_p99_latency_from_the_histogram(prometheus: Prometheus, traffic: Traffic) -> None:
    result = prometheus.query(
        "histogram_quantile(0.99, sum by (le) (rate(geco_request_duration_seconds_bucket[1m])))"
    )
    assert len(result) == 1, result
    p99 = _value(result[0])
    assert math.isfinite(p99) and 0 < p99 < 10, p99


@pytest.mark.slow
def test_nfe_mean(prometheus: Prometheus, traffic: Traffic) -> None:
    result = prometheus.query("sum(rate(geco_nfe_sum[1m])) / sum(rate(geco_nfe_count[1m]))")
    assert len(result) == 1, result
    mean = _value(result[0])
    assert 1 <= mean <= 30, mean  # K_max of the bundled model is 30


@pytest.mark.slow
def test_every_dashboard_and_rule_expression_evaluates(
    prometheus: Prometheus, traffic: Traffic
) -> None:
    errors, empty = [], []
    for where, expr in _all_expressions():
        try:
            result = prometheus.query(expr)
        except PromQLError as exc:
            errors.append(f"{where}: {exc}")
            continue
        # After the traffic every dashboard query has data (a panel that stays empty on a
        # serving server is a broken panel); alert expressions are empty while all is well.
        if where.startswith("dashboard") and not result:
            empty.append(f"{where}: {expr}")
    assert not errors, "\n".join(errors)
    assert not empty, "no data:\n" + "\n".join(empty)


def _rules(prometheus: Prometheus) -> list[dict]:
    return [rule for group in prometheus.api("rules")["groups"] for rule in group["rules"]]


@pytest.mark.slow
def test_prometheus_loads_and_evaluates_every_rule(
    prometheus: Prometheus, traffic: Traffic
) -> None:
    expected = {name for path in RULE_FILES for name, _ in rule_expressions(path)}

    def evaluated() -> list[dict] | None:
        rules = _rules(prometheus)
        never = [r["name"] for r in rules if r.get("lastEvaluation", "").startswith("0001")]
        return rules if rules and not never else None

    rules = wait_for(evaluated, RULES_WAIT_S, "every rule to be evaluated once", interval_s=0.5)
    assert {r["name"] for r in rules} == expected
    bad = [
        (r["name"], r.get("health"), r.get("lastError")) for r in rules if r.get("health") != "ok"
    ]
    assert not bad, bad
    for name in recorded_names(RULE_FILES):  # the recording rules produce series
        assert prometheus.query(name), name


@pytest.mark.slow
def test_server_down_alert_sees_the_dead_target(prometheus: Prometheus, traffic: Traffic) -> None:
    (expr,) = [
        e for n, e in rule_expressions(PROMETHEUS_DIR / "alerts.yml") if n == "GecoServerDown"
    ]
    down = prometheus.query(expr)
    assert len(down) == 1 and down[0]["metric"]["job"] == "geco-serve", down


@pytest.mark.slow
def test_no_other_alert_fires_on_a_healthy_server(prometheus: Prometheus, traffic: Traffic) -> None:
    # Not GecoServerDown (the dead target), nor GecoOODRateSpike: the traffic asks for OOD
    # answers on purpose, and its short window makes the flagged share jumpy.
    firing = {
        name: prometheus.query(expr)
        for name, expr in rule_expressions(PROMETHEUS_DIR / "alerts.yml")
        if name.startswith("Geco") and name not in ("GecoServerDown", "GecoOODRateSpike")
    }
    assert not any(firing.values()), firing
