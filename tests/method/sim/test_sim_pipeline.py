"""The Meta-World benchmark command end to end (a smaller ``--quick``), OOD metrics, plots."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")

from geco.checkpoint import load_config
from geco.commands.plots import nfe_histogram, roc_points
from geco.sim.call_detection import CallDetectionSettings, _detector
from geco.sim.rollout import EpisodeResult

ROOT = Path(__file__).resolve().parents[3]
#: ``--quick`` shrunk to one task and the fewest rows of every table (well under 30 s).
SMOKE = [
    "--quick",
    "--set", "tasks=[\"reach-v3\"]",
    "--set", "ood_tasks=[\"faucet-open-v3\"]",
    "--set", "demos=4",
    "--set", "train_steps=200",
    "--set", "episodes=2",
    "--set", "ablation_episodes=1",
    "--set", "ood_episodes=2",
    "--set", "ood_calibration_episodes=2",
    "--set", "episode_steps=40",
    "--set", "k_max=[5, 20]",
    "--set", "rf_steps=[5, 20]",
    "--set", "alphas=[0.8, 1.0]",
    "--set", "taus=[2, 8]",
]  # fmt: skip


def _run(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "benchmarks.metaworld.run", *SMOKE, "--out", str(out), *extra]
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
@pytest.mark.bench_smoke
def test_quick_benchmark_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    run = _run(out)
    assert run.returncode == 0, run.stderr[-3000:]
    for name in (
        "RESULTS.md",
        "results.json",
        "ood/ood.json",
        "ood/ood.md",
        "ood/roc.png",
        "ood-no-early-exit/ood.md",
    ):
        assert (out / name).stat().st_size > 0, name
    for png in ("nfe_rollouts", "nfe_histogram", "roc", "roc_no_early_exit"):
        assert (out / "plots" / f"{png}.png").stat().st_size > 1000
    evals = {p.parent.name for p in (out / "evals").glob("*/eval.json")}
    assert evals == {
        "rf-5",
        "rf-20",
        "geco-k5",
        "geco-k20",
        "tau2-k20",
        "tau8-k20",
        "geco-alpha1-k20",
    }
    assert all((out / "evals" / e / "eval.md").is_file() for e in evals)
    text = (out / "RESULTS.md").read_text()
    for heading in (
        "## Table 1",
        "## α ablation",
        "## τ ablation",
        "## OOD detection",
        "## Claims",
    ):
        assert heading in text
    assert "| GeCO, K_max 20 |" in text and "| RF, 20 steps |" in text
    results = json.loads((out / "results.json").read_text())
    tau = results["tau"]
    main = load_config(out / "checkpoints" / "geco")
    assert main.sampler.tolerance == tau in (2, 8)  # τ* becomes the checkpoint's default ...
    assert main.sampler.max_steps == 10  # ... with the K_max its OOD thresholds were set at
    assert main.ood.score_threshold is not None and main.ood.leaky_bucket.capacity is not None
    card = (out / "checkpoints" / "geco" / "README.md").read_text()
    assert "## Evaluation" in card and "## Rebuild" in card and "OOD score threshold" in card
    # A resumed run reuses the demos, checkpoints and evaluations and reproduces the tables.
    again = _run(out, "--resume")
    assert again.returncode == 0, again.stderr[-3000:]
    table1 = text.split("## Table 1")[1].split("## α")[0]
    assert table1 == (out / "RESULTS.md").read_text().split("## Table 1")[1].split("## α")[0]


def _episode(residuals: list[list[float]]) -> EpisodeResult:
    return EpisodeResult("t", 0, nfe=[len(r) for r in residuals], residuals=residuals)


def test_ood_rates_and_time_saved_on_known_traces() -> None:
    s = CallDetectionSettings(
        id_tasks=("a",), ood_tasks=("b",), episode_steps=80, calls_per_episode=2
    )
    quiet, loud = [[5.0, 0.5]] * 4, [[5.0, 0.5], [5.0, 0.5], [5.0, 3.0], [5.0, 3.0]]
    runs = {"test": [_episode(quiet), _episode(quiet)], "ood": [_episode(loud), _episode(quiet)]}
    picks = {"test": [[0, 1], [2, 3]], "ood": [[2, 3], [0, 1]]}
    row = _detector("raw", lambda e: [r[-1] for r in e.residuals or []], 1.0, runs, picks, s, 8)
    assert row.tpr == 1.0 and row.tnr == 0.5 and row.id_aborted == 0.0
    assert row.auroc == 0.75  # half the OOD calls score above every ID call, half tie
    # The loud episode is flagged at its third call, made at env step 16 of 80.
    assert row.time_saved == pytest.approx((1 - 16 / 80) / 2)


def test_roc_points_and_histogram(tmp_path: Path) -> None:
    fpr, tpr = roc_points([0.1, 0.2, 0.3], [0.25, 0.4])
    assert (fpr[0], tpr[0], fpr[-1], tpr[-1]) == (0.0, 0.0, 1.0, 1.0)
    assert np.all(np.diff(fpr) >= 0) and np.all(np.diff(tpr) >= 0)
    path = nfe_histogram({"K_max 5": [5, 5, 3], "K_max 10": [2, 10]}, tmp_path / "h.png")
    assert path.stat().st_size > 1000


@pytest.mark.slow
@pytest.mark.bench_smoke
def test_investigation_applies_the_chosen_tau_to_a_checkpoint(tmp_path: Path) -> None:
    checkpoint = tmp_path / "mt10"
    bundled = ROOT / "models" / "geco-metaworld-mt10"
    checkpoint.mkdir()
    for name in ("config.json", "model.safetensors", "README.md"):
        (checkpoint / name).write_bytes((bundled / name).read_bytes())
    command = [
        sys.executable, "-m", "benchmarks.metaworld.investigate", "--quick",
        "--checkpoint", str(checkpoint), "--out", str(tmp_path / "inv"),
        "--k-max", "5", "--taus", "16", "--ood-taus", "16", "--apply", "4",
    ]  # fmt: skip
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr[-3000:]
    text = (tmp_path / "inv" / "investigation.md").read_text()
    assert "| 16 | " in text and "GeCO (NFE used)" in text
    cfg = load_config(checkpoint)
    assert cfg.sampler.tolerance == 4.0 and cfg.sampler.max_steps == 10
    applied = json.loads((tmp_path / "inv" / "applied" / "ood-tau4" / "ood.json").read_text())
    assert cfg.ood.score_threshold == applied["calibrated"]["score_threshold"]
    card = (checkpoint / "README.md").read_text()
    assert "(τ and OOD thresholds)" in card and "τ 4.0" in card


@pytest.mark.slow
@pytest.mark.bench_smoke
def test_alpha_check_trains_one_ablation_model_and_tabulates_it(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "benchmarks.metaworld.alpha_check", "--quick",
               "--alpha", "1.0", "--taus", "2,16", "--out", str(tmp_path)]  # fmt: skip
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr[-3000:]
    assert load_config(tmp_path / "checkpoints" / "geco-alpha1").objective.alpha == 1.0
    text = (tmp_path / "alpha.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith(("| 2 |", "| 16 |"))]
    assert len(rows) == 2
    assert not (tmp_path / "checkpoints" / "rf").exists()  # only the asked-for model is trained
