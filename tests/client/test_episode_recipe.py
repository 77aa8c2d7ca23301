"""The episode calibration recipe's pieces that need no rollout: the config rewrite keeps every
byte but ``ood.episode``, and the loop wrappers send what a real-time or scene-shifted robot
sends. The wrappers run over a scripted reply source (the thing under test is what they send)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geco_client import BasePolicy, OODWatchdog
from geco_client.episode import CALL_KINDS, EpisodeTest

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # ``recipes`` lives at the repository root, not installed
    sys.path.insert(0, str(ROOT))


@pytest.mark.parametrize("name", ["geco-metaworld-mt10", "geco-metaworld-mt10-camera"])
def test_writing_the_episode_test_changes_only_ood_episode(tmp_path: Path, name: str) -> None:
    from geco.checkpoint import load_config
    from recipes.episode_calibration import write_episode_test

    model = tmp_path / name
    model.mkdir()
    shutil.copy(ROOT / "models" / name / "config.json", model)
    before = json.loads((model / "config.json").read_text())
    kinds = {k: (0.1 * i, 1.0 + i) for i, k in enumerate(CALL_KINDS)}
    test = EpisodeTest(3.5, 0.5, kinds=kinds, prompts={"open the door": {"cold": (0.2, 0.9)}})
    write_episode_test(model, test)
    after = json.loads((model / "config.json").read_text())
    episode = after["ood"].pop("episode")
    before["ood"].pop("episode")
    assert after == before  # floats parsed back equal: bit-identical values
    assert EpisodeTest.from_wire(episode) == EpisodeTest.from_wire(test.wire())
    assert load_config(model).ood.episode is not None
    # Outside the episode block, the file's lines are the same lines.
    lines = (model / "config.json").read_text().splitlines()
    original = (ROOT / "models" / name / "config.json").read_text().splitlines()
    start = original.index('    "episode": {')
    assert lines[:start] == original[:start]
    assert lines[-20:] == original[-20:]


class Echo(BasePolicy):
    """Answers with what it was sent; warm-started when ``prev_actions`` came."""

    def __init__(self) -> None:
        self.sent: list[dict[str, Any]] = []

    def get_server_metadata(self) -> dict[str, Any]:
        return {
            "model": "echo",
            "observation_spec": [{"key": "prompt", "kind": "prompt"}],
            "action_spec": {"steps_per_call": 4, "horizon": 8},
            "ood": {"episode": None},
        }

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        self.sent.append(obs)
        return {
            "actions": np.zeros((8, 2), np.float32),
            "ood_score": 0.0,
            "ood": False,
            "warm_started": obs.get("prev_actions") is not None,
        }


def test_loop_wrappers_send_a_prefix_and_another_prompt() -> None:
    from recipes.local_policy import FixedDelay, PromptAs, Recorder

    echo = Echo()
    recorder = Recorder(OODWatchdog(echo, mode="call"))
    policy = PromptAs(FixedDelay(recorder, 2), {"turn the dial": "reach the goal position"})
    policy.infer({"prompt": "turn the dial"})
    policy.infer({"prompt": "turn the dial", "prev_actions": np.zeros((4, 2))})
    policy.infer({"prompt": "other", "prev_actions": np.zeros((1, 2))})
    assert [o.get("inference_delay", 0) for o in echo.sent] == [0, 2, 1]  # at most the sent
    assert [o["prompt"] for o in echo.sent] == ["reach the goal position"] * 2 + ["other"]
    assert [c.kind for c in recorder.calls] == ["first", "warm_prefix", "warm_prefix"]
    policy.reset()
    assert recorder.calls == []
    with pytest.raises(ValueError, match="delay"):
        FixedDelay(echo, 0)


@pytest.mark.parametrize("model", ["geco-metaworld-mt10", "geco-metaworld-mt10-camera"])
def test_the_bundled_episode_test_has_every_call_kind(model: str) -> None:
    from geco.checkpoint import load_config

    episode = load_config(ROOT / "models" / model).ood.episode
    assert episode is not None
    test = EpisodeTest.from_wire(episode.model_dump(mode="json"))
    assert test.calibrated_kinds == CALL_KINDS
    assert all(set(kinds) == set(CALL_KINDS) for kinds in test.prompts.values())
    assert test.budget == 0.05 and test.calibration["recipe"].startswith("python -m recipes.")
