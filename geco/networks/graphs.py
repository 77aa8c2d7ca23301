"""CUDA graphs for the optimisation step: the field replayed from one captured graph per
padded batch size, instead of launching its few dozen small kernels one by one.

At serving batch sizes a field evaluation on a GPU is launch-bound (kernels of microseconds,
each launched from Python), so capturing it once and replaying it removes most of a step's
cost. Batches are padded up to the next bucket (1, 2, 4, … 64 rows): rows of every field
network are independent (per-sample norms, no batch statistics), so padding rows change
nothing for the real ones. Each bucket's graph is checked against the eager field when it is
captured; a capture that fails or disagrees logs a warning and that bucket stays eager.
CPU tensors, and batches above the largest bucket, go straight to the eager field.

Not yet measured on a GPU (none was available when this was written): see
``benchmarks/serving/RESULTS.md``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch import Tensor

from geco.sampler import Field

log = logging.getLogger(__name__)

BUCKETS = (1, 2, 4, 8, 16, 32, 64)


@dataclass
class _Captured:
    graph: torch.cuda.CUDAGraph
    x: Tensor  # [bucket, T, D] static input
    cond: Tensor  # [bucket, N, E] static input
    out: Tensor  # [bucket, T, D] static output


class GraphedField:
    """``field(x [b, T, D], cond [b, N, E]) -> [b, T, D]``, replayed from CUDA graphs."""

    def __init__(self, field: Field, buckets: tuple[int, ...] = BUCKETS) -> None:
        self.field = field
        self.buckets = buckets
        self._graphs: dict[tuple, _Captured | None] = {}

    def __call__(self, x: Tensor, cond: Tensor) -> Tensor:
        b = x.shape[0]
        size = next((s for s in self.buckets if s >= b), None)
        if not x.is_cuda or size is None:
            return self.field(x, cond)
        key = (size, tuple(x.shape[1:]), tuple(cond.shape[1:]), x.dtype, cond.dtype, x.device)
        if key not in self._graphs:
            self._graphs[key] = self._capture(size, x, cond)
        captured = self._graphs[key]
        if captured is None:
            return self.field(x, cond)
        captured.x[:b].copy_(x)
        captured.cond[:b].copy_(cond)
        captured.graph.replay()
        return captured.out[:b].clone()  # the static output is overwritten by the next replay

    def _capture(self, size: int, x: Tensor, cond: Tensor) -> _Captured | None:
        b = x.shape[0]
        try:
            static_x = torch.zeros((size, *x.shape[1:]), dtype=x.dtype, device=x.device)
            static_cond = torch.zeros((size, *cond.shape[1:]), dtype=cond.dtype, device=x.device)
            static_x[:b].copy_(x)
            static_cond[:b].copy_(cond)
            # Warm-up on a side stream before capture, as torch.cuda.graph requires.
            side = torch.cuda.Stream(device=x.device)
            side.wait_stream(torch.cuda.current_stream(x.device))
            with torch.cuda.stream(side):
                for _ in range(2):
                    self.field(static_x, static_cond)
            torch.cuda.current_stream(x.device).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                static_out = self.field(static_x, static_cond)
            graph.replay()
            eager = self.field(x, cond)
            if not torch.allclose(static_out[:b], eager, rtol=1e-4, atol=1e-5):
                raise RuntimeError("the replayed graph disagrees with the eager field")
        except Exception as exc:  # capture is an optimisation: never fail a request over it
            log.warning("CUDA graph for batch %d not used (eager instead): %s", size, exc)
            return None
        return _Captured(graph, static_x, static_cond, static_out)
