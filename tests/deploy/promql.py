"""What the dashboard, the alert rules and a ``/metrics`` page name: small parsers for the
exposition format's families and labels, for PromQL (metric names, grouping labels, label
matchers) and for the Grafana dashboard's and the rule files' expressions."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml


def metric_families(exposition: str) -> dict[str, str]:
    """``# TYPE`` families of a /metrics page: family name → type."""
    families = {}
    for line in exposition.splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split(maxsplit=3)
            families[name] = kind
    return families


def series_names(families: Mapping[str, str]) -> set[str]:
    """Every series name Prometheus stores for these families (histogram parts, _created)."""
    names = set()
    for name, kind in families.items():
        if kind == "histogram":
            names |= {f"{name}_bucket", f"{name}_sum", f"{name}_count", f"{name}_created"}
        elif kind == "counter":
            base = name.removesuffix("_total")
            names |= {f"{base}_total", f"{base}_created"}
        else:
            names.add(name)
    return names


def sample_labels(exposition: str) -> dict[str, set[str]]:
    """Series name → the label names its samples carry on a /metrics page."""
    labels: dict[str, set[str]] = {}
    for line in exposition.splitlines():
        if not line or line.startswith("#"):
            continue
        match = re.match(r"([A-Za-z_:][A-Za-z0-9_:]*)(\{([^}]*)\})?", line)
        if match:
            names = set(re.findall(r'([A-Za-z_][A-Za-z0-9_]*)="', match.group(3) or ""))
            labels.setdefault(match.group(1), set()).update(names)
    return labels


#: Grafana's template variables, as a dashboard's queries use them, with the values the test
#: queries Prometheus with (``$model`` = the dashboard's "All" value).
GRAFANA_VARIABLES = {
    "$__rate_interval": "1m",
    "$__interval": "15s",
    "$__range": "1h",
    "${model}": ".*",
    "$model": ".*",
}
#: Series Prometheus itself makes for every target.
PROMETHEUS_SERIES = {"up", "scrape_duration_seconds", "scrape_samples_scraped"}
TARGET_LABELS = {"job", "instance"}

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'|`[^`]*`')
_GROUPING = re.compile(r"\b(by|without|on|ignoring|group_left|group_right)\s*\(([^)]*)\)")
_WORD = re.compile(r"[A-Za-z_:][A-Za-z0-9_:]*")
_KEYWORDS = {"and", "or", "unless", "bool", "offset", "atan2", "inf", "nan"}
_SELECTOR = re.compile(r"([A-Za-z_:][A-Za-z0-9_:]*)\s*\{((?:[^}\"]|\"(?:[^\"\\]|\\.)*\")*)\}")
_MATCHER = re.compile(r'([A-Za-z_][A-Za-z0-9_]*)\s*(=~|!~|!=|=)\s*"((?:[^"\\]|\\.)*)"')


def substitute_grafana(expr: str) -> str:
    for name, value in sorted(GRAFANA_VARIABLES.items(), key=lambda kv: -len(kv[0])):
        expr = expr.replace(name, value)
    if "$" in expr:
        raise ValueError(f"unknown Grafana variable in {expr!r}: add it to GRAFANA_VARIABLES")
    return expr


def metric_names(expr: str) -> set[str]:
    """The metric (series) names a PromQL expression selects.

    Strings, label matchers, ranges and grouping clauses are removed; of the words left, those
    followed by ``(`` are functions or aggregations and the rest, less PromQL's keywords and
    the letters of numbers and durations, are metric names.
    """
    text = _STRING.sub('""', expr)
    text = re.sub(r"\{[^}]*\}", " ", text)
    text = re.sub(r"\[[^\]]*\]", " ", text)
    text = _GROUPING.sub(" ", text)
    names = set()
    for match in _WORD.finditer(text):
        word, before = match.group(), text[: match.start()]
        if before and (before[-1].isdigit() or before[-1] == "."):
            continue  # 1e3, 0.5, or a duration after offset
        if text[match.end() :].lstrip().startswith("("):
            continue  # a function or an aggregation
        if word.lower() in _KEYWORDS:
            continue
        names.add(word)
    return names


def grouping_labels(expr: str) -> set[str]:
    labels = set()
    for _, inside in _GROUPING.findall(_STRING.sub('""', expr)):
        labels |= {label.strip() for label in inside.split(",") if label.strip()}
    return labels


def label_matchers(expr: str) -> list[tuple[str, str, str, str]]:
    """``(metric, label, operator, value)`` of every ``metric{label op "value"}`` matcher."""
    found = []
    for metric, inside in _SELECTOR.findall(expr):
        for label, op, value in _MATCHER.findall(inside):
            found.append((metric, label, op, value))
    return found


def dashboard_queries(dashboard: Mapping[str, Any]) -> list[tuple[str, str]]:
    """``(where, PromQL)`` of every panel target (rows' nested panels too) and every
    ``label_values(metric, label)`` template query (as the selector ``metric``)."""
    queries = []

    def walk(panels: Iterable[Mapping[str, Any]]) -> None:
        for panel in panels:
            for target in panel.get("targets", []):
                if target.get("expr"):
                    queries.append(
                        (f"panel {panel.get('title')!r} {target['refId']}", target["expr"])
                    )
            walk(panel.get("panels", []))

    walk(dashboard.get("panels", []))
    for variable in dashboard.get("templating", {}).get("list", []):
        if variable.get("type") != "query":
            continue
        query = variable["query"]
        query = query.get("query", "") if isinstance(query, dict) else query
        match = re.fullmatch(r"\s*label_values\(\s*([^,]+?)\s*,\s*(\w+)\s*\)\s*", query)
        if not match:
            raise ValueError(f"template variable {variable['name']}: unsupported query {query!r}")
        queries.append((f"variable {variable['name']!r}", match.group(1)))
    return queries


def rule_expressions(rules_file: Path) -> list[tuple[str, str]]:
    """``(rule name, PromQL)`` of every recording and alerting rule in a rules file."""
    found = []
    for group in yaml.safe_load(rules_file.read_text())["groups"]:
        for rule in group["rules"]:
            found.append((rule.get("alert") or rule["record"], rule["expr"]))
    return found


def recorded_names(rules_files: Iterable[Path]) -> set[str]:
    return {
        rule["record"]
        for path in rules_files
        for group in yaml.safe_load(path.read_text())["groups"]
        for rule in group["rules"]
        if "record" in rule
    }
