"""Meta-World demonstrations: successes only, fresh layouts, reproducible, seed ranges."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")

from geco.cli import main
from geco.data import EpisodeDataset
from geco.sim.collect import collect
from geco.sim.envs import (
    EVAL_SEED_BASE,
    HELD_OUT,
    MT10,
    PROMPTS,
    STATE_KEY,
    TaskEnv,
    resolve_tasks,
)

#: The reach expert needs about 47 steps; capped at 45, many layouts fail and must be dropped.
TIGHT = 45


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("collect") / "reach"
    collect(["reach-v3"], 4, out, max_steps=TIGHT, attempts_factor=5, progress=False)
    return out


def test_only_successful_episodes_are_kept(reach_demos: Path) -> None:
    dataset = EpisodeDataset(reach_demos)
    info = dataset.meta.info
    stats = info["per_task"]["reach-v3"]
    assert dataset.meta.num_episodes == stats["episodes"] == 4
    assert stats["attempts"] > 4, "the tight cap should have made some attempts fail"
    env = TaskEnv("reach-v3")
    for (start, end), seed in zip(dataset.episode_bounds(), info["seeds"]["reach-v3"], strict=True):
        assert end - start <= TIGHT
        # Replaying the stored actions from the episode's layout seed reproduces it exactly and
        # the success flag is set at the last stored step, not before.
        state = env.reset(seed)
        np.testing.assert_array_equal(state.astype(np.float32), dataset.columns[STATE_KEY][start])
        flags = [env.step(a)[1] for a in dataset.actions[start:end].numpy()]
        assert flags[-1] and not any(flags[:-1])


def test_layouts_are_fresh_per_episode(reach_demos: Path) -> None:
    dataset = EpisodeDataset(reach_demos)
    states = dataset.columns[STATE_KEY]
    first = np.stack([states[start].numpy() for start, _ in dataset.episode_bounds()])
    goals = first[:, -3:]
    assert len({tuple(g.round(4)) for g in goals}) == len(goals), "goal positions repeat"
    # Object positions differ between layouts too (push: the puck at state[4:7]).
    env = TaskEnv("push-v3")
    puck = [env.reset(seed)[4:7] for seed in (0, 1, 2)]
    assert np.linalg.norm(puck[0] - puck[1]) > 1e-3 and np.linalg.norm(puck[1] - puck[2]) > 1e-3
    assert all(s < EVAL_SEED_BASE for s in dataset.meta.info["seeds"]["reach-v3"])
    assert dataset.meta.prompts == (PROMPTS["reach-v3"],)


@pytest.mark.slow  # a pool of worker processes
def test_collection_is_the_same_for_any_worker_count(tmp_path: Path) -> None:
    one = collect(["reach-v3", "push-v3"], 2, tmp_path / "a", workers=1, progress=False)
    two = collect(["reach-v3", "push-v3"], 2, tmp_path / "b", workers=2, progress=False)
    assert one["per_task"] == two["per_task"]
    a, b = EpisodeDataset(tmp_path / "a"), EpisodeDataset(tmp_path / "b")
    assert a.meta.info["seeds"] == b.meta.info["seeds"]
    assert bool((a.actions == b.actions).all())


def test_task_lists_and_seed_guard(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert resolve_tasks("mt10") == tuple(MT10)
    assert resolve_tasks("reach, held-out") == ("reach-v3", *HELD_OUT)
    assert not set(MT10) & set(HELD_OUT)
    with pytest.raises(ValueError, match="unknown task"):
        resolve_tasks("reach,fly-v3")
    assert main(["collect", "--output", str(tmp_path / "x"), "--tasks", "fly"]) == 2
    assert "unknown task 'fly'" in capsys.readouterr().err
    too_high = str(EVAL_SEED_BASE - 1)
    assert main(["collect", "--output", str(tmp_path / "x"), "--seed", too_high]) == 2
    assert "evaluation layouts" in capsys.readouterr().err


def test_collect_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demos"
    code = main(["collect", "--output", str(out), "--tasks", "reach", "--episodes", "2",
                 "--no-progress"])  # fmt: skip
    assert code == 0
    assert '"episodes": 2' in capsys.readouterr().out
    assert EpisodeDataset(out).meta.num_episodes == 2


@pytest.mark.parametrize("sub", ["collect", "eval", "ood"])
def test_simulation_subcommand_help(sub: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main([sub, "--help"])
    assert info.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: geco {sub}")
