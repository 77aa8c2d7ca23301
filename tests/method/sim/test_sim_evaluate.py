"""Closed-loop evaluation: the planner interface, batching, determinism, reports, commands."""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("metaworld")

from geco.checkpoint import load_config
from geco.cli import main
from geco.commands.reports import eval_markdown, write_eval
from geco.config import EncoderConfig, MLPConfig, ObjectiveConfig
from geco.data import EpisodeDataset
from geco.recipe import config_for_dataset
from geco.sim.collect import collect
from geco.sim.envs import EVAL_SEED_BASE, STATE_KEY, expert, quiet_experts
from geco.sim.evaluate import EvalPool, evaluate
from geco.sim.planner import PlannerInfo, PlannerSpec, PlanParams
from geco.sim.rollout import EvalSettings, episode_specs, rollout
from geco.training import TrainConfig, Trainer

TASKS = ("reach-v3", "push-v3")
SMALL = EvalSettings(tasks=TASKS, episodes=2, episode_steps=40, batch=3, progress=False)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Tiny GeCO and rectified-flow checkpoints trained on a few demos (read-only)."""
    root = tmp_path_factory.mktemp("sim")
    dataset = EpisodeDataset(collect(TASKS, 3, root / "data", progress=False)["output"])
    out = {}
    for kind in ("geco", "rf"):
        cfg = config_for_dataset(
            dataset,
            network=MLPConfig(hidden_dim=32, depth=1, time_conditioning=kind == "rf"),
            objective=ObjectiveConfig(kind=kind),
            encoder=EncoderConfig(embed_dim=16),
        )
        train = TrainConfig(steps=20, batch_size=32, progress=False, save_every=100)
        out[kind] = Trainer(cfg, train, dataset, root / kind).run()
    return out


class ExpertPlanner:
    """A planner that is not a checkpoint: repeats the scripted expert's current action."""

    info = PlannerInfo("expert", "geco", 16, 8, 1, 0.0)

    def __init__(self) -> None:
        self.batches: list[int] = []
        quiet_experts()

    def plan(
        self, observations: Sequence[Mapping[str, Any]], params: Sequence[PlanParams]
    ) -> list[Any]:
        self.batches.append(len(observations))
        outs = []
        for obs in observations:
            task = "reach-v3" if obs["prompt"].startswith("reach") else "push-v3"
            action = expert(task).get_action(obs[STATE_KEY].astype(np.float64))
            outs.append(_Out(np.repeat(action[None], 16, 0).astype(np.float32)))
        return outs


@dataclass
class _Out:
    actions: np.ndarray
    nfe: int = 1
    converged: bool = True
    ood_score: float = 0.0
    residual_norms: tuple[float, ...] = (0.0,)


def test_rollout_batches_planning_calls_through_the_planner_interface() -> None:
    planner = ExpertPlanner()
    settings = EvalSettings(tasks=("reach-v3",), episodes=3, episode_steps=120, batch=2)
    results = rollout(planner, episode_specs(("reach-v3",), 3), settings)
    assert planner.batches and max(planner.batches) == 2  # one call serves every active env
    assert sum(planner.batches) == sum(len(r.nfe) for r in results)
    assert all(r.success for r in results), "the expert, replanned every 8 steps, reaches"
    for r in results:
        assert len(r.nfe) == -(-r.steps // 8)  # 8 of 16 actions executed per call


def _without_seconds(summary: dict[str, Any]) -> dict[str, Any]:
    return {
        t: {k: v for k, v in d.items() if k != "seconds"} for t, d in summary["per_task"].items()
    }


def test_evaluation_is_deterministic_under_a_seed(checkpoints: dict[str, Path]) -> None:
    spec = PlannerSpec(str(checkpoints["geco"]))
    settings = EvalSettings(**{**SMALL.__dict__, "max_steps": 6, "tolerance": 5.0})
    a, ra = evaluate(spec, settings)
    b, rb = evaluate(spec, settings)
    assert [(r.success, r.nfe, r.scores) for r in ra] == [(r.success, r.nfe, r.scores) for r in rb]
    assert a["per_task"] == {
        k: {**v, "seconds": a["per_task"][k]["seconds"]} for k, v in b["per_task"].items()
    }
    assert all(r.seed >= EVAL_SEED_BASE for r in ra)  # never a demonstrated layout
    other, ro = evaluate(spec, EvalSettings(**{**settings.__dict__, "seed": 7}))
    assert [r.seed for r in ro] != [r.seed for r in ra]
    assert other["mean"]["max_steps"] == 6 and other["mean"]["tolerance"] == 5.0
    assert max(n for r in ra for n in r.nfe) <= 6


@pytest.mark.slow  # a pool of worker processes
def test_two_processes_match_each_other(checkpoints: dict[str, Path]) -> None:
    spec = PlannerSpec(str(checkpoints["rf"]))
    settings = EvalSettings(**{**SMALL.__dict__, "workers": 2, "max_steps": 3})
    with EvalPool(2) as pool:
        first, r1 = evaluate(spec, settings, pool=pool)
        _, r2 = evaluate(spec, settings, pool=pool)
    assert [(r.success, r.nfe, r.steps) for r in r1] == [(r.success, r.nfe, r.steps) for r in r2]
    assert first["mean"]["mean_nfe"] == 3.0  # rectified flow: the fixed Euler step count
    assert [r.seed for r in r1] == [s.seed for s in episode_specs(TASKS, 2)]


def test_reports_and_eval_command(
    checkpoints: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    summary, results = evaluate(PlannerSpec(str(checkpoints["geco"])), SMALL)
    table = eval_markdown(summary)
    assert all(t in table for t in TASKS) and "**mean**" in table
    folder = write_eval(tmp_path / "report", summary, results)
    payload = json.loads((folder / "eval.json").read_text())
    assert len(payload["episodes"]) == 4 and payload["mean"]["calls"] == summary["mean"]["calls"]
    assert (folder / "eval.md").read_text().startswith("# Evaluation")
    args = ["eval", str(checkpoints["geco"]), "--tasks", "reach", "--episodes", "1",
            "--episode-steps", "16", "--max-steps", "4", "--no-progress",
            "--out", str(tmp_path / "cli")]  # fmt: skip
    assert main(args) == 0
    assert "reach-v3" in capsys.readouterr().out
    assert (tmp_path / "cli" / "eval.json").is_file()
    assert main(["eval", str(tmp_path / "missing"), "--tasks", "reach"]) == 2
    assert main(["eval", str(checkpoints["geco"]), "--episode-steps", "501"]) == 2


def test_ood_command_writes_tables_and_thresholds(
    checkpoints: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    geco, rf = tmp_path / "geco", tmp_path / "rf"
    shutil.copytree(checkpoints["geco"], geco)
    shutil.copytree(checkpoints["rf"], rf)
    args = ["ood", str(geco), "--per-call", "--baseline", str(rf), "--id-tasks", "reach",
            "--ood-tasks", "faucet-open", "--episodes", "2", "--calibration-episodes", "2",
            "--ood-episodes", "2", "--max-steps", "4", "--episode-steps", "24",
            "--calls-per-episode", "3", "--write-thresholds", "--no-progress",
            "--out", str(tmp_path / "ood")]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "Baseline (flow-matching loss, t=1)" in out and "GeCO (leaky bucket" in out
    report = json.loads((tmp_path / "ood" / "ood.json").read_text())
    methods = [r["method"].split(" (")[1].split(",")[0] for r in report["rows"]]
    expected = ["flow-matching loss", "raw score)", "moving average", "leaky bucket", "NFE used)"]
    assert methods == expected
    nfe = report["rows"][-1]["scores"]
    # The NFE detector reads the steps each call used: whole numbers within the budget of 4.
    assert all(v in (1.0, 2.0, 3.0, 4.0) for v in nfe["id"] + nfe["ood"])
    assert all(len(r["scores"]["ood"]) == 2 * 3 for r in report["rows"])  # J calls per episode
    assert (tmp_path / "ood" / "roc.png").stat().st_size > 1000
    assert load_config(geco).ood.score_threshold == report["calibrated"]["score_threshold"]
    assert load_config(geco).ood.leaky_bucket.capacity is not None
    assert load_config(rf).ood.score_threshold is not None
    assert main(["ood", str(rf), "--id-tasks", "reach", "--ood-tasks", "faucet-open"]) == 2


def test_ood_benchmark_quick_runs_every_shift_kind_and_serves_its_calibration(
    checkpoints: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from geco.policy import GeCOPolicy, PolicyRequest
    from geco.sim.envs import MT10, observation

    geco = tmp_path / "geco"
    shutil.copytree(checkpoints["geco"], geco)
    args = ["ood", str(geco), "--quick", "--baseline", str(checkpoints["rf"]), "--write",
            "--no-progress", "--out", str(tmp_path / "shifts")]  # fmt: skip
    assert main(args) == 0
    assert "instruction mismatch" in capsys.readouterr().out
    report = json.loads((tmp_path / "shifts" / "ood-shifts.json").read_text())
    shifts = ["task", "layout", "sensor", "instruction"]  # geco ood's default --shifts
    for name in ("contrast", "norm", "nfe", "early"):
        assert set(report["per_call_auroc"][name]) == set(shifts)
    assert set(report["baseline"]["per_call_auroc"]) == set(shifts)
    for detector in report["per_episode"].values():
        assert set(detector) == {"none", *shifts}
        assert all(0.0 <= row["stopped"] <= 1.0 for row in detector.values())
    # --write: the checkpoint now serves the contrast, its flags and the episode test.
    cfg = load_config(geco)
    assert cfg.ood.contrast is not None and cfg.ood.episode is not None
    assert cfg.ood.score_threshold == report["served"]["thresholds"]["cold"]
    assert cfg.sampler.warm_start.ood_score == "contrast"
    assert cfg.sampler.warm_start.probe.max_steps == 3
    policy = GeCOPolicy.from_checkpoint(geco)
    state = np.zeros(39, dtype=np.float32)
    (out,) = policy.infer([PolicyRequest(observation(state, next(iter(MT10))), seed=1)])
    assert out.ood == (out.ood_score > cfg.ood.score_threshold)
