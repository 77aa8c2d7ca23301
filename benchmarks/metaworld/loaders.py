"""Typed readers of the library reports these benchmarks cache and resume from.

``ood.json`` (``geco.sim.call_detection``) and ``ood-shifts.json``
(``geco.sim.shift_detection``) are written by their report's ``to_json``; each reader here is
its inverse, so ``reader(json.loads(text)).to_json()`` dumps to the same text.
"""

from __future__ import annotations

from typing import Any

from geco.config import OODConfig
from geco.sim.call_detection import CallDetectionReport, CallDetectionSettings, DetectorRow
from geco.sim.shift_detection import (
    BaselineReport,
    EpisodeStops,
    ServedCalibration,
    ShiftReport,
    ShiftSettings,
)


def call_detection_from_json(report: dict[str, Any]) -> CallDetectionReport:
    """The report an ``ood.json`` holds."""
    s = report["settings"]
    settings = CallDetectionSettings(
        **{**s, "id_tasks": tuple(s["id_tasks"]), "ood_tasks": tuple(s["ood_tasks"])}
    )
    rows = [DetectorRow(**r) for r in report["rows"]]
    calibrated = OODConfig.model_validate(report["calibrated"])
    return CallDetectionReport(settings, calibrated, report["success"], rows)


def shift_report_from_json(report: dict[str, Any]) -> ShiftReport:
    """The report an ``ood-shifts.json`` holds (keys it does not know, e.g. ``wall_s``, are
    left to the caller)."""
    baseline = report.get("baseline")
    return ShiftReport(
        settings=ShiftSettings.from_json(report["settings"]),
        success=report["success"],
        nfe=report["nfe"],
        per_call_auroc=report["per_call_auroc"],
        per_episode={
            name: {g: EpisodeStops(**stops) for g, stops in groups.items()}
            for name, groups in report["per_episode"].items()
        },
        call_false_alarm_rate=report["call_false_alarm_rate"],
        served=ServedCalibration.from_json(report["served"]),
        baseline=None if baseline is None else BaselineReport(**baseline),
    )
