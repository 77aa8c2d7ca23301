"""The Meta-World benchmarks' typed results: each ``to_json`` is the JSON the script writes
(keys, order, optional keys), and each typed reader of a cached library report is the inverse
of that report's ``to_json``, byte for byte once dumped."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from benchmarks.metaworld.loaders import call_detection_from_json, shift_report_from_json
from benchmarks.metaworld.ood import ShiftRun
from benchmarks.metaworld.report import RunResults, Tables
from benchmarks.metaworld.tables import Timing, timings_table
from benchmarks.metaworld.warm_results import (
    CallTiming,
    Compute,
    Design,
    OodRow,
    WarmTables,
    summarize,
)
from geco.config import ContrastScore, OODConfig, Standardisation
from geco.sim.call_detection import CallDetectionReport, CallDetectionSettings, DetectorRow
from geco.sim.rollout import EpisodeResult
from geco.sim.shift_detection import (
    BaselineReport,
    EpisodeStops,
    ServedCalibration,
    ShiftReport,
    ShiftSettings,
)

pytestmark = pytest.mark.timeout(60)


def _call_report() -> CallDetectionReport:
    row = DetectorRow(
        method="GeCO (raw score)", auroc=0.75, tnr=0.5, tpr=1.0, time_saved=0.4, id_aborted=0.0,
        threshold=1.25, auroc_per_task={"b": 0.75}, scores={"id": [0.5, 0.5], "ood": [3.0, 0.5]},
    )  # fmt: skip
    settings = CallDetectionSettings(id_tasks=("a",), ood_tasks=("b",), tolerance=2.0)
    success = {"geco": {"calibration": 1.0, "test": 0.5, "ood": 0.0, "ood_per_task": {"b": 0.0}}}
    return CallDetectionReport(settings, OODConfig(score_threshold=1.25), success, [row])


def _shift_report() -> ShiftReport:
    contrast = ContrastScore(
        early=Standardisation(mean=0.1, std=1.0), late=Standardisation(mean=-1.0, std=0.5)
    )
    stops = EpisodeStops(stopped=0.5, time_saved=0.25, calls_to_detection=None, episodes=2)
    return ShiftReport(
        settings=ShiftSettings(id_tasks=("a", "c"), ood_tasks=("b",), shifts=("task", "sensor")),
        success={"none": 1.0, "task": 0.0},
        nfe={"none": 2.5},
        per_call_auroc={"contrast": {"task": 0.9, "sensor": 0.6}},
        per_episode={"episode test (contrast)": {"none": stops, "task": stops}},
        call_false_alarm_rate={"cold": 0.1, "warm": 0.1},
        served=ServedCalibration(contrast, contrast, 1.5, 1.25, {"drift": 0.5}),
        baseline=BaselineReport(per_call_auroc={"task": 0.7}, success={"none": 0.9}),
    )


def _dumped(payload: object) -> str:
    return json.dumps(payload, indent=1)


def test_call_detection_reader_is_the_inverse_of_to_json() -> None:
    text = _dumped(_call_report().to_json())
    assert _dumped(call_detection_from_json(json.loads(text)).to_json()) == text


@pytest.mark.parametrize("baseline", [True, False], ids=["with-baseline", "geco-only"])
def test_shift_run_reads_back_what_it_wrote(baseline: bool) -> None:
    report = _shift_report()
    if not baseline:
        report = replace(report, baseline=None)
    text = _dumped(ShiftRun(report, 12.5).to_json())
    run = ShiftRun.from_json(json.loads(text))
    assert run.wall_s == 12.5 and list(json.loads(text))[-1] == "wall_s"
    assert _dumped(run.to_json()) == text
    bare = _dumped(report.to_json())  # a report without a recorded wall time
    assert _dumped(shift_report_from_json(json.loads(bare)).to_json()) == bare
    assert ShiftRun.from_json(json.loads(bare)).wall_s is None


def test_run_results_json_drops_scores_and_rates_it_lacks() -> None:
    summary = {"per_task": {"a": {"success": 1.0}}, "mean": {"success": 1.0, "mean_nfe": 3.0}}
    tables = Tables(table1=[("RF, 5 steps", summary)], alpha=[(0.8, summary)], tau=[(2.0, summary)])
    timings = {"collect": Timing(1.5, "9 env steps/s"), "ood": Timing(2.0)}
    results = RunResults("cmd", 2.0, tables, _call_report(), timings, {"geco": {"seconds": 1.0}})
    payload = json.loads(json.dumps(results.to_json()))
    assert list(payload) == ["command", "tau", "tables", "ood", "timings", "trained"]
    assert list(payload["tables"]) == ["table1", "alpha", "tau"]
    assert payload["tables"]["alpha"] == [[0.8, summary]]
    assert "scores" not in payload["ood"]["rows"][0]
    assert list(payload["ood"]) == ["settings", "calibrated", "success", "rows"]
    assert payload["timings"] == {"collect": {"seconds": 1.5, "rate": "9 env steps/s"},
                                  "ood": {"seconds": 2.0}}  # fmt: skip
    assert timings_table(timings).splitlines()[-1] == "| ood | 2.0 |  |"


def _episode(task: str, success: bool, scores: list[float]) -> EpisodeResult:
    return EpisodeResult(
        task, 0, success=success, nfe=[5, 2], scores=scores, jumps=[0.2], probe_nfe=[0, 0],
        warm=1, inner_jump_sum=0.3, inner_pairs=3,
    )  # fmt: skip


def test_row_summary_writes_ood_keys_only_with_held_out_episodes() -> None:
    ids = [_episode("a", True, [0.1, 0.2]), _episode("c", False, [0.2, 0.1])]
    cold = summarize(ids, [])
    assert list(cold.to_json()) == [
        "success", "per_task", "episodes", "calls", "mean_nfe", "mean_nfe_after_first",
        "probe_nfe", "sequential_nfe", "warm_fraction", "jump", "inner",
    ]  # fmt: skip
    assert cold.success == 0.5 and cold.mean_nfe == 3.5 and cold.inner == pytest.approx(0.1)
    scored = summarize(ids, [_episode("b", False, [0.9, 0.8])]).to_json()
    assert list(scored)[-2:] == ["auroc", "ood_success"] and scored["auroc"] == 1.0


def test_design_json_keeps_the_order_recipes_read_and_marks_the_contrast() -> None:
    row = summarize([_episode("a", True, [0.1])], [])
    design = Design(
        cold=row, iterate={"x": row}, chosen_iterate="x", overlap={"y": row}, chosen_overlap="y",
        hold={"z": row}, chosen_hold="z", hold_delay=4, budget={"w": row}, chosen_budget="w",
        warm_budget=(2, None), rf_cold=row, rf={"t₀ = 0.4": row}, chosen_rf="t₀ = 0.4",
        rf_start_time=0.4, warm_start={"offset": 1}, ood_rows={"cold": OodRow(0.8, 0.0)},
        chosen_ood="cold", ood_score="first_residual", probe_budget=5, warm_ood=OODConfig(),
        design_probe_budget=5,
    )  # fmt: skip
    payload = json.loads(json.dumps(design.to_json()))
    assert list(payload)[-6:] == [
        "ood_rows", "chosen_ood", "ood_score", "probe_budget", "warm_ood", "design_probe_budget",
    ]  # fmt: skip
    assert payload["warm_budget"] == [2, None] and payload["ood_rows"]["cold"]["serve"] is None
    assert payload["warm_ood"] == OODConfig().model_dump(mode="json")
    served = json.loads(json.dumps(replace(design, contrast_served=True).to_json()))
    assert list(served)[-1] == "contrast_served" and "contrast_served" not in payload


def test_tables_and_compute_json() -> None:
    row = summarize([_episode("a", True, [0.1])], [])
    tables = json.loads(json.dumps(WarmTables({"GeCO cold": row}, {0: {"n": row}}).to_json()))
    assert list(tables) == ["main", "delay"] and set(tables["delay"]) == {"0"}
    timing = CallTiming(
        calls=3, mean_ms=1.0, p50_ms=1.0, p99_ms=2.0, mean_nfe=2.0, rows_evaluated=3.0
    )
    compute = Compute({"cold": timing}, field_ms_batch1=0.1, field_ms_batch2=0.15).to_json()
    assert list(compute) == ["cold", "field_ms_batch1", "field_ms_batch2"]
    assert list(compute["cold"]) == [
        "calls", "mean_ms", "p50_ms", "p99_ms", "mean_nfe", "rows_evaluated",
    ]  # fmt: skip
