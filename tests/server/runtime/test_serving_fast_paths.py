"""The serving fast paths give the same answers as the plain ones they replace.

numpy state normalisation on the event loop vs the torch ``Normalizer``; one batched pass of a
shared image encoder over all views vs one call per view; ``outputs`` over several calls vs
``finish`` row by row; the malloc thresholds of ``geco_server.runtime.allocator``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from geco.config import EncoderConfig, ObservationFeature, ObservationSpec
from geco.encoders import ImageEncoder, ObservationEncoder
from geco.errors import ObservationError
from geco.policy import GeCOPolicy, PolicyRequest
from geco_server.runtime.allocator import keep_large_buffers
from geco_server.runtime.warmup import neutral_observation


@pytest.fixture(scope="module")
def policy(tiny_checkpoint: Path) -> GeCOPolicy:
    return GeCOPolicy.from_checkpoint(tiny_checkpoint)


def _state_key(policy: GeCOPolicy) -> str:
    return next(f.key for f in policy.cfg.observation.features if f.kind == "state")


def test_prepared_state_is_bit_identical_to_torch_normalisation(policy: GeCOPolicy) -> None:
    key = _state_key(policy)
    rng = np.random.default_rng(0)
    shape = policy.normalizer.state[key][0].shape
    for scale in (1e-3, 1.0, 1e3, 1e6):
        obs = [neutral_observation(policy.cfg) for _ in range(3)]
        for o in obs:
            o[key] = (rng.standard_normal(shape) * scale).astype(np.float32)
        prepared = policy.prepare(obs)[key]
        states = torch.from_numpy(np.stack([o[key] for o in obs]))
        expected = policy.normalizer.normalize_state(key, states)  # the training path's twin
        assert prepared.dtype == torch.float32
        assert torch.equal(prepared, expected)


def test_state_overflowing_the_normalisation_is_refused(policy: GeCOPolicy) -> None:
    key = _state_key(policy)
    obs = neutral_observation(policy.cfg)
    obs[key] = np.full(policy.normalizer.state[key][0].shape, 3e38, dtype=np.float32)
    with pytest.raises(ObservationError, match="too large"):
        policy.prepare([obs])


def test_shared_image_encoder_batches_views_like_one_call_per_view() -> None:
    views = tuple(
        ObservationFeature(key=f"cam{i}", kind="image", dtype="uint8", shape=(16, 16, 3))
        for i in range(3)
    )
    spec = ObservationSpec(features=views, prompts=())
    torch.manual_seed(0)
    encoder = ObservationEncoder(spec, EncoderConfig(embed_dim=8, image_channels=(4, 8))).eval()
    batch = {v.key: torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8) for v in views}
    with torch.inference_mode():
        got = encoder(batch)
        shared = encoder.images["cam0"]
        assert isinstance(shared, ImageEncoder)
        per_view = [shared(batch[v.key]) for v in views]
        expected = torch.stack(per_view, dim=1) + encoder.feature_embedding
    assert got.shape == (2, 3, 8)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


def test_outputs_of_several_calls_equal_them_one_by_one(policy: GeCOPolicy) -> None:
    obs = [neutral_observation(policy.cfg) for _ in range(3)]
    seeds = [7, 8, 9]
    with torch.inference_mode():  # as the server's worker runs
        cond = policy.encode(obs)
        x0 = torch.stack([policy.initial_noise(s) for s in range(3)])
        opt = policy.optimization()
        opt.join(range(3), x0, cond, [3, 3, 3], [0.0, 0.0, 0.0])
        rows = []
        for _ in range(3):  # the budget: every row is done after its 3 steps
            rows += opt.step()
        assert not opt.active
        plans = [policy.plan(PolicyRequest(o, seed=s)) for o, s in zip(obs, seeds, strict=True)]
        together = policy.outputs(plans, rows, [None] * 3, [None] * 3)
        alone_outputs = [
            policy.outputs([plan], [row], [None], [None])[0]
            for plan, row in zip(plans, rows, strict=True)
        ]
    assert len(rows) == 3
    for row, seed, out, alone in zip(rows, seeds, together, alone_outputs, strict=True):
        assert row.nfe == 3
        np.testing.assert_array_equal(out.actions, alone.actions)
        assert out.actions.dtype == np.float32 and out.seed == seed
        assert (out.nfe, out.ood_score, out.ood) == (alone.nfe, alone.ood_score, alone.ood)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt is glibc's")
def test_malloc_thresholds_apply_on_glibc() -> None:
    assert keep_large_buffers() is True
