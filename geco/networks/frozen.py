"""The GeCO field traced and frozen for CPU inference: one call per field evaluation, not one
Python round trip per layer.

An eager MLP field step is some twenty ATen calls, and each hands the GIL back to Python and
takes it again. In a server that is twenty chances per step for a thread decoding a scoring
upload (or reading a robot's request) to hold the GIL when the model's worker wants it back.
Traced with ``torch.jit.trace`` and frozen (weights inlined as constants), the field runs as
one graph that releases the GIL once. Measured on the bundled MT10 model, 1 torch thread:

- ``/score`` beside its decoding threads: 0.845 → 0.907× the in-process floor (JSON lines);
- a single robot's call in process: 6.85 → 5.28 ms at the median (less dispatch per layer).

The graph runs the same ATen kernels on the same weights, so it is checked to give the eager
field's output bit for bit (random inputs, several batch sizes) before it is used; a network
that cannot be traced, or whose trace disagrees, keeps the eager field (with a warning).
``optimize_numerics=False``: none of freezing's numerics-changing passes run.

Frozen means the weights are copied: a model trained after the policy was built would not be
seen, so only inference-only policies freeze (``GeCOPolicy.from_checkpoint``). TorchScript is
deprecated in recent PyTorch; where it is gone the eager field is used, with a warning.
"""

from __future__ import annotations

import logging
import warnings

import torch
from torch import Tensor, nn

from geco.sampler import Field

log = logging.getLogger(__name__)

#: Batch sizes the frozen field is checked at against the eager one.
CHECK_ROWS = (1, 5, 64)


class _StationaryField(nn.Module):
    """``field(x, cond)`` as a module, so tracing sees its parameters."""

    def __init__(self, field: Field, owner: nn.Module) -> None:
        super().__init__()
        self.owner = owner
        self._field = field

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        return self._field(x, cond)


def frozen_field(
    field: Field, owner: nn.Module, x_shape: tuple[int, int], cond_shape: tuple[int, int]
) -> Field | None:
    """``field`` (a method of ``owner``, in eval mode, on the CPU) traced and frozen, for rows
    ``[b, *x_shape]`` conditioned on ``[b, *cond_shape]``; None where that fails or disagrees
    with ``field``."""
    module = _StationaryField(field, owner).eval()
    generator = torch.Generator().manual_seed(0)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # TorchScript's deprecation and tracer notices
            example = _inputs(3, x_shape, cond_shape, generator)
            traced = torch.jit.trace(module, example, check_trace=False)
            frozen = torch.jit.freeze(traced, optimize_numerics=False)
            for rows in CHECK_ROWS:
                x, cond = _inputs(rows, x_shape, cond_shape, generator)
                if not torch.equal(frozen(x, cond), field(x, cond)):
                    log.warning("the traced field disagrees with the eager one: kept eager")
                    return None
    except Exception as exc:  # a network tracing cannot take, or no TorchScript at all
        log.warning("the field cannot be traced (%s: %s): kept eager", type(exc).__name__, exc)
        return None
    return frozen


def _inputs(
    rows: int,
    x_shape: tuple[int, int],
    cond_shape: tuple[int, int],
    generator: torch.Generator,
) -> tuple[Tensor, Tensor]:
    x = torch.randn((rows, *x_shape), generator=generator)
    return x, torch.randn((rows, *cond_shape), generator=generator)
