"""The frozen field (``geco.networks.frozen``): a checkpoint loaded for inference evaluates its
field as one traced graph that gives the eager field's output bit for bit; a field that cannot
be traced, or whose trace disagrees, stays eager; a policy built on a model (one that may still
be trained) stays eager unless told."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from geco.config import GeCOConfig
from geco.networks.frozen import frozen_field
from geco.policy import GeCOPolicy, PolicyRequest
from geco.toy import STATE_KEY, label_state

BUNDLED = Path(__file__).resolve().parents[2] / "models"


class _Scaled(nn.Module):
    """A field of one weight, with a hook to misbehave under tracing."""

    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.tensor(0.5))
        self.calls = 0

    def field(self, x: Tensor, cond: Tensor) -> Tensor:
        return x * self.weight + cond.mean(dim=(1, 2))[:, None, None]

    def counting_field(self, x: Tensor, cond: Tensor) -> Tensor:
        self.calls += 1  # Python state: the trace records the count it saw as a constant
        return x * self.weight + self.calls

    def untraceable_field(self, x: Tensor, cond: Tensor) -> Tensor:
        if torch.jit.is_tracing():
            raise RuntimeError("no tracing here")
        return x * self.weight


def test_a_traceable_field_freezes_to_the_same_numbers() -> None:
    owner = _Scaled().eval()
    frozen = frozen_field(owner.field, owner, (4, 2), (3, 5))
    assert frozen is not None and frozen is not owner.field
    x, cond = torch.randn(7, 4, 2), torch.randn(7, 3, 5)
    with torch.inference_mode():
        assert torch.equal(frozen(x, cond), owner.field(x, cond))


@pytest.mark.parametrize("name", ["counting_field", "untraceable_field"])
def test_a_field_that_traces_wrong_or_not_at_all_stays_eager(
    name: str, caplog: pytest.LogCaptureFixture
) -> None:
    owner = _Scaled().eval()
    with caplog.at_level(logging.WARNING, logger="geco.networks.frozen"):
        assert frozen_field(getattr(owner, name), owner, (4, 2), (3, 5)) is None
    assert "kept eager" in caplog.text


@pytest.mark.parametrize("folder", ["geco-metaworld-mt10", "geco-metaworld-mt10-camera"])
def test_a_bundled_checkpoint_freezes_and_answers_as_the_eager_field(folder: str) -> None:
    """Actions, NFE and scores of cold and warm calls, bit for bit, against the eager field."""
    frozen = GeCOPolicy.from_checkpoint(BUNDLED / folder)
    eager = GeCOPolicy.from_checkpoint(BUNDLED / folder, freeze_field=False)
    assert isinstance(frozen.field, torch.jit.ScriptModule)
    assert not isinstance(eager.field, torch.jit.ScriptModule)
    cfg = frozen.cfg
    rng = np.random.default_rng(0)
    requests = []
    for i in range(6):
        prev = None
        if i % 2:  # a warm call: the unexecuted rest of a chunk
            prev = rng.uniform(-0.5, 0.5, (cfg.action.horizon - 2, cfg.action.dim))
        requests.append(PolicyRequest(_observation(cfg, rng), seed=i, prev_actions=prev))
    for a, b in zip(frozen.infer(requests), eager.infer(requests), strict=True):
        assert a.actions.tobytes() == b.actions.tobytes()
        assert (a.nfe, a.ood_score, a.residual_norms) == (b.nfe, b.ood_score, b.residual_norms)


def _observation(cfg: GeCOConfig, rng: np.random.Generator) -> dict[str, object]:
    obs: dict[str, object] = {}
    for feature in cfg.observation.features:
        if feature.kind == "prompt":
            obs[feature.key] = cfg.observation.prompts[0]
        elif feature.kind == "state":
            stats = cfg.normalization.state[feature.key]
            mean, std = np.asarray(stats.mean), np.asarray(stats.std)
            obs[feature.key] = (mean + std * rng.standard_normal(mean.size) / 3).astype("f4")
        else:
            obs[feature.key] = rng.integers(0, 256, feature.shape, dtype=np.uint8)
    return obs


def test_a_policy_built_on_a_model_keeps_the_eager_field(tiny_checkpoint: Path) -> None:
    """A model handed to the constructor may still be trained: freezing (a copy of its
    weights) would not see that, so the constructor does not freeze unless told."""
    loaded = GeCOPolicy.from_checkpoint(tiny_checkpoint)
    assert isinstance(loaded.field, torch.jit.ScriptModule)
    built = GeCOPolicy(loaded.cfg, loaded.model)
    assert not isinstance(built.field, torch.jit.ScriptModule)
    obs = {STATE_KEY: label_state(1, 3), "prompt": "go to target 1"}
    request = PolicyRequest(obs, seed=3)
    before = built.infer([request])[0].actions
    with torch.no_grad():
        for p in built.model.network.parameters():
            p.mul_(1.5)  # what a training step does to the weights
    assert built.infer([request])[0].actions.tobytes() != before.tobytes()
