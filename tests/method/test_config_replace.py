"""``geco.config.replace``: copies with changes that are validated, unlike ``model_copy``."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from geco.config import (
    GeCOConfig,
    MovingAverageFilter,
    OODConfig,
    SamplerConfig,
    UNet1dConfig,
    replace,
)


def test_replace_applies_changes_and_keeps_the_original(tiny_config: GeCOConfig) -> None:
    before = tiny_config.model_dump()
    new = replace(tiny_config, name="renamed", provenance={"note": "x"})
    assert isinstance(new, GeCOConfig)
    assert (new.name, new.provenance) == ("renamed", {"note": "x"})
    assert new.sampler == tiny_config.sampler
    assert tiny_config.model_dump() == before
    assert tiny_config.name != "renamed"


def test_replace_validates_field_constraints(tiny_config: GeCOConfig) -> None:
    with pytest.raises(ValidationError, match="format_version"):
        replace(tiny_config, format_version=99)
    with pytest.raises(ValidationError) as info:
        replace(tiny_config, sampler={"tolerance": -1.0})
    assert [e["loc"] for e in info.value.errors()] == [("sampler", "tolerance")]
    assert "sampler.tolerance" in str(info.value)
    # model_copy, by contrast, builds the invalid config without a word.
    assert tiny_config.model_copy(update={"format_version": 99}).format_version == 99


def test_replace_runs_cross_field_rules(tiny_config: GeCOConfig) -> None:
    # rf needs a time-conditioned network: GeCOConfig's model validator must run again.
    with pytest.raises(ValidationError, match="time_conditioning"):
        replace(tiny_config, objective={"kind": "rf"})
    rf = replace(tiny_config, objective={"kind": "rf"}, network={"time_conditioning": True})
    assert rf.objective.kind == "rf" and rf.network.time_conditioning
    with pytest.raises(ValidationError, match="steps_per_call"):
        replace(tiny_config, action={"steps_per_call": tiny_config.action.horizon + 1})


def test_replace_nested_dicts_merge_and_instances_replace(tiny_config: GeCOConfig) -> None:
    calibrated = replace(tiny_config, ood={"score_threshold": 1.5, "moving_average": {"window": 3}})
    assert calibrated.ood.score_threshold == 1.5
    assert calibrated.ood.moving_average == MovingAverageFilter(window=3)
    assert calibrated.ood.leaky_bucket == tiny_config.ood.leaky_bucket
    assert calibrated.ood.detector == tiny_config.ood.detector

    sampler = SamplerConfig(max_steps=7, tolerance=0.1)
    assert replace(tiny_config, sampler=sampler).sampler == sampler
    assert replace(tiny_config, ood=OODConfig()).ood == OODConfig()

    # Another member of the discriminated network union: an instance replaces the MLP; a
    # mapping then updates the U-Net it holds, validated (kernel sizes must be odd).
    unet = replace(tiny_config, network=UNet1dConfig(channels=(8,)))
    assert unet.network == UNet1dConfig(channels=(8,))
    assert replace(unet, network={"kernel_size": 5}).network == UNet1dConfig(
        channels=(8,), kernel_size=5
    )
    with pytest.raises(ValidationError, match="kernel_size must be odd"):
        replace(unet, network={"kernel_size": 2})


def test_replace_on_a_nested_model_and_unknown_fields(tiny_config: GeCOConfig) -> None:
    ood = replace(tiny_config.ood, detector="leaky_bucket")
    assert isinstance(ood, OODConfig) and ood.detector == "leaky_bucket"
    with pytest.raises(ValidationError, match="detector"):
        replace(tiny_config.ood, detector="nonsense")
    with pytest.raises(TypeError, match="tolerence"):
        replace(tiny_config, sampler={"tolerence": 0.1})
    with pytest.raises(TypeError, match="nmae"):
        replace(tiny_config, nmae="x")
