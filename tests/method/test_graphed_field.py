"""GraphedField: eager pass-through on the CPU; on a GPU (when present) the same numbers."""

from __future__ import annotations

import pytest
import torch

from geco.config import MLPConfig
from geco.networks.graphs import GraphedField
from geco.networks.mlp import MLPField


def _field(device: str) -> MLPField:
    torch.manual_seed(0)
    return MLPField(MLPConfig(hidden_dim=32, depth=2), 4, 2, 2, 8).to(device).eval()


def test_cpu_tensors_go_straight_to_the_eager_field():
    net = _field("cpu")
    graphed = GraphedField(lambda x, c: net(x, c, None))
    x, cond = torch.randn(3, 4, 2), torch.randn(3, 2, 8)
    with torch.inference_mode():
        assert torch.equal(graphed(x, cond), net(x, cond, None))
    assert graphed._graphs == {}  # nothing captured off the GPU


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_replayed_graphs_match_the_eager_field_for_padded_batches():
    net = _field("cuda")
    graphed = GraphedField(lambda x, c: net(x, c, None))
    with torch.inference_mode():
        for b in (1, 3, 5, 3, 17):
            x = torch.randn(b, 4, 2, device="cuda")
            cond = torch.randn(b, 2, 8, device="cuda")
            torch.testing.assert_close(graphed(x, cond), net(x, cond, None), rtol=1e-4, atol=1e-5)
    assert all(g is not None for g in graphed._graphs.values())
    assert {key[0] for key in graphed._graphs} == {1, 4, 8, 32}
