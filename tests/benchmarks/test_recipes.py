"""The recipes that build ``models/`` (``recipes/``) stay true to what is bundled there."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest

from geco.checkpoint import load_config
from recipes import camera_bundle, camera_profiles, metaworld_mt10

ROOT = Path(__file__).resolve().parents[2]
MT10 = ROOT / "models" / "geco-metaworld-mt10"


@pytest.mark.timeout(30)
def test_mt10_recipe_writes_the_bundled_served_defaults() -> None:
    sampler = load_config(MT10).sampler
    assert sampler.max_steps == metaworld_mt10.SAMPLER["max_steps"]
    assert sampler.tolerance == metaworld_mt10.SAMPLER["tolerance"]
    bundled = sampler.warm_start.model_dump(mode="json")
    for key, value in metaworld_mt10.WARM_START.items():
        assert bundled[key] == value, key
    # What the recipe leaves out is what the OOD calibration writes afterwards.
    assert set(bundled) - set(metaworld_mt10.WARM_START) == {"ood"}


@pytest.mark.timeout(30)
def test_mt10_recipe_fine_tunes_as_the_bundled_weights_were() -> None:
    provenance = load_config(MT10).provenance
    assert provenance["steps"] == metaworld_mt10.FINETUNE["steps"]
    command = provenance["command"]
    assert f"--warm-fraction {metaworld_mt10.WARM_FRACTION:g}" in command
    assert "--lr 1e-4" in command and "--warmup-steps 100" in command
    assert provenance["base_steps"] == 20_000


@pytest.mark.timeout(30)
def test_camera_bundle_reads_the_profile_its_run_recorded() -> None:
    report = json.loads(json.dumps({"profile": asdict(camera_profiles.FULL)}))
    assert camera_bundle.profile_of(report) == camera_profiles.FULL
