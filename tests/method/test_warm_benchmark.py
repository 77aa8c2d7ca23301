"""``python -m benchmarks.metaworld.warm --quick`` end to end: every stage of the warm-start
benchmark (design tables, the cold/warm table, the delay table, compute per call) on tiny models."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("metaworld")

ROOT = Path(__file__).resolve().parents[2]
MODULE = "benchmarks.metaworld.warm"
TIMEOUT_S = 300


@pytest.mark.slow  # trains two tiny models and runs ~40 short evaluations (~35 s)
@pytest.mark.timeout(TIMEOUT_S + 60)
@pytest.mark.bench_smoke
def test_quick_run_writes_every_table(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", MODULE, "--quick", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=TIMEOUT_S, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    page = (tmp_path / "WARM.md").read_text()
    for section in ("## 1. Design", "## 2. Cold vs warm", "## 3. Inference delay", "## 4. Compute"):
        assert section in page
    results = json.loads((tmp_path / "results.json").read_text())
    main = results["tables"]["main"]
    warm, cold = main["GeCO warm"], main["GeCO cold"]
    assert warm["warm_fraction"] > 0 and cold["warm_fraction"] == 0
    assert cold["probe_nfe"] == 0 and 0.0 <= warm["auroc"] <= 1.0
    design = results["design"]
    assert design["ood_score"] in ("first_residual", "probe", "final_residual")
    assert (warm["probe_nfe"] > 0) == (design["ood_score"] == "probe")
    assert set(results["tables"]["delay"]) == {"0", "1", "2", "4"}
    probe = results["compute"][f"warm + {design['probe_budget']}-step probe row"]
    assert probe["rows_evaluated"] > probe["mean_nfe"]
