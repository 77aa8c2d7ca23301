"""The serving benchmarks' typed results: a latency summary's JSON is the one the result files
hold (keys and order, the empty case), and reading one back gives the same summary."""

from __future__ import annotations

import json
import math

import pytest

from benchmarks.serving.common import ROOT, LatencySummary, summarize

pytestmark = pytest.mark.timeout(60)

KEYS = ["n", "p50_ms", "p90_ms", "p99_ms", "mean_ms"]


def test_a_summary_writes_the_keys_in_order_and_reads_back() -> None:
    summary = summarize([1.0, 2.0, 3.0, 4.0, 100.0])
    assert list(summary.to_json()) == KEYS
    assert (summary.n, summary.p50_ms, summary.mean_ms) == (5, 3.0, 22.0)
    assert LatencySummary.from_json(json.loads(json.dumps(summary.to_json()))) == summary


def test_an_empty_summary_is_n_0_and_has_no_figures() -> None:
    empty = summarize([])
    assert empty.to_json() == {"n": 0}
    assert math.isnan(empty.p50_ms)
    assert LatencySummary.from_json({"n": 0}).to_json() == {"n": 0}


def test_the_committed_results_summaries_read_back_unchanged() -> None:
    """Every latency summary in the committed serving results (any map with these keys) is
    read and written back as it was: the files and the typed results agree."""
    found = 0

    def walk(node: object) -> None:
        nonlocal found
        if isinstance(node, dict):
            if list(node) == KEYS:
                found += 1
                assert LatencySummary.from_json(node).to_json() == node
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(json.loads((ROOT / "benchmarks/serving/results/results.json").read_text()))
    assert found > 10
