"""The warm and served benchmarks take a rectified-flow checkpoint only when its training run
finished: one stopped between saves (a ``config.json`` beside a ``train_state`` short of its
steps) is named as unfinished, so it is resumed, not silently used as the baseline."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.metaworld.warm import STATE_DIR, rf_unfinished

pytestmark = pytest.mark.timeout(60)


def _checkpoint(folder: Path, step: int | None, steps: int = 20) -> Path:
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    if step is not None:
        (folder / STATE_DIR).mkdir()
        state = {"step": step, "train": {"steps": steps}}
        (folder / STATE_DIR / "state.json").write_text(json.dumps(state))
    return folder


def test_a_run_stopped_between_saves_is_unfinished(tmp_path: Path) -> None:
    why = rf_unfinished(_checkpoint(tmp_path / "rf", step=10))
    assert why == "an unfinished training run (step 10 of 20)"


def test_a_finished_run_or_a_bare_checkpoint_is_taken(tmp_path: Path) -> None:
    assert rf_unfinished(_checkpoint(tmp_path / "done", step=20)) is None
    assert rf_unfinished(_checkpoint(tmp_path / "bare", step=None)) is None


def test_no_checkpoint_is_said_so(tmp_path: Path) -> None:
    assert rf_unfinished(tmp_path) == "no RF checkpoint"
