"""The bundled Meta-World default: it loads, and it still does what its model card says."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytest.importorskip("metaworld")

from geco.checkpoint import load_config
from geco.sim.evaluate import evaluate
from geco.sim.planner import PlannerSpec
from geco.sim.rollout import EvalSettings

CHECKPOINT = Path(__file__).resolve().parents[3] / "models" / "geco-metaworld-mt10"
TASKS = ("reach-v3", "drawer-close-v3")
EPISODES = 10


def _card_success(task: str) -> float:
    card = (CHECKPOINT / "README.md").read_text()
    match = re.search(rf"^- success {re.escape(task)}: ([0-9.]+)$", card, re.MULTILINE)
    assert match, f"the model card gives no success for {task}"
    return float(match.group(1))


def test_the_bundled_checkpoint_loads_with_its_calibration():
    cfg = load_config(CHECKPOINT)
    assert cfg.ood.score_threshold is not None
    assert cfg.action.horizon == 16 and cfg.action.steps_per_call == 8
    assert len(cfg.observation.prompts) >= 10


@pytest.mark.slow
@pytest.mark.rollout
def test_a_short_evaluation_matches_the_model_card():
    settings = EvalSettings(
        tasks=TASKS, episodes=EPISODES, seed=7_000, batch=EPISODES, progress=False
    )
    summary, _ = evaluate(PlannerSpec(str(CHECKPOINT)), settings)
    for task in TASKS:
        measured = summary["per_task"][task]["success"]
        # 10 episodes: allow for binomial noise around the card's 50-episode figure.
        assert measured >= _card_success(task) - 0.3, (task, measured, _card_success(task))
