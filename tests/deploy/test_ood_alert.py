"""``GecoOODRateSpike`` against the model's calibrated false-alarm rate, evaluated by
Prometheus's own rule engine (``promtool test rules``) over synthetic traffic: 30 minutes of
answers at 1 per second per model, a share of them flagged.

- in-distribution traffic flags at the calibrated per-call rate (0.1 for the bundled model),
  or at twice it by chance: the alert stays quiet;
- a model calibrated at a higher rate (0.2) whose ID traffic flags 30 % — above the old
  absolute 25 % — stays quiet too: the rule is relative to the calibration;
- OOD traffic (60 % flagged) fires once the ``for: 5m`` has passed, not before.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

ALERTS = Path(__file__).resolve().parents[2] / "deploy" / "prometheus" / "alerts.yml"
MINUTES = 30
#: model → (flags per minute out of 60 answers, calibrated per-call false-alarm rate)
TRAFFIC = {
    "id-at-rate": (6, 0.1),
    "id-twice-rate": (12, 0.1),
    "id-high-calibration": (18, 0.2),
    "ood": (36, 0.1),
}


def _series(model: str, flags: int, rate: float) -> list[dict[str, str]]:
    return [
        {"series": f'geco_nfe_count{{model="{model}", start="warm"}}', "values": f"0+60x{MINUTES}"},
        {"series": f'geco_ood_flags_total{{model="{model}"}}', "values": f"0+{flags}x{MINUTES}"},
        {"series": f'geco_ood_false_alarm_rate{{model="{model}"}}', "values": f"{rate}x{MINUTES}"},
    ]


def _annotations() -> dict[str, str]:
    rules = yaml.safe_load(ALERTS.read_text())
    rule = next(
        r for g in rules["groups"] for r in g["rules"] if r.get("alert") == "GecoOODRateSpike"
    )
    return {
        "summary": "60% of model ood's answers are flagged OOD",
        "description": rule["annotations"]["description"],
    }


def _unit_test(tmp_path: Path) -> Path:
    expected = {"exp_labels": {"severity": "warning", "model": "ood"}}
    expected["exp_annotations"] = _annotations()  # type: ignore[assignment]
    test: dict[str, Any] = {
        "rule_files": [str(ALERTS)],
        "evaluation_interval": "1m",
        "tests": [
            {
                "interval": "1m",
                "input_series": [
                    s for model, (f, r) in TRAFFIC.items() for s in _series(model, f, r)
                ],
                "alert_rule_test": [
                    # ``for: 5m`` has not passed at 4 minutes: nothing fires yet ...
                    {"eval_time": "4m", "alertname": "GecoOODRateSpike", "exp_alerts": []},
                    # ... the OOD model alone firing later, and still at the end.
                    {"eval_time": "15m", "alertname": "GecoOODRateSpike", "exp_alerts": [expected]},
                    {"eval_time": "29m", "alertname": "GecoOODRateSpike", "exp_alerts": [expected]},
                ],
            }
        ],
    }
    path = tmp_path / "ood-alert-test.yml"
    path.write_text(yaml.safe_dump(test, sort_keys=False))
    return path


@pytest.mark.timeout(60)
def test_ood_alert_is_relative_to_the_calibrated_rate(promtool: str, tmp_path: Path) -> None:
    result = subprocess.run(
        [promtool, "test", "rules", str(_unit_test(tmp_path))],
        capture_output=True,
        text=True,
        timeout=50,
    )
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.timeout(60)
def test_the_same_rules_fail_when_in_distribution_traffic_would_fire(
    promtool: str, tmp_path: Path
) -> None:
    # The check can fail: expecting the alert for an ID model is refused by the rule engine.
    path = _unit_test(tmp_path)
    test = yaml.safe_load(path.read_text())
    alert = test["tests"][0]["alert_rule_test"][1]["exp_alerts"][0]
    alert["exp_labels"]["model"] = "id-high-calibration"
    path.write_text(yaml.safe_dump(test, sort_keys=False))
    result = subprocess.run(
        [promtool, "test", "rules", str(path)], capture_output=True, text=True, timeout=50
    )
    assert result.returncode != 0 and "id-high-calibration" in result.stdout + result.stderr
