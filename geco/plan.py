"""What a planning call is, decided before any compute: its kind, rows, budgets, OOD score
rule and the calibration that judges it.

``GeCOPolicy.plan(request)`` makes a ``CallPlan``; ``GeCOPolicy.infer`` and the server's
scheduler both execute plans (``geco.execution``) and neither derives any of it again. A
scheduler reads a call's row count from ``CallPlan.rows`` to keep its batch cap.

Call kinds (``CallKind``), also the keys of the calibrations a model carries:

- ``first``: an episode's first call, from noise;
- ``cold``: a replan from noise after the first call;
- ``warm``: a replan that starts from the unexecuted tail of the last chunk (``prev_actions``);
- ``warm_prefix``: a warm replan that also holds a committed prefix (``inference_delay`` > 0).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from geco.config import OODConfig
from geco.scores import ScoreRule


class CallKind(str, enum.Enum):
    FIRST = "first"
    COLD = "cold"
    WARM = "warm"
    WARM_PREFIX = "warm_prefix"

    @property
    def warm(self) -> bool:
        return self in (CallKind.WARM, CallKind.WARM_PREFIX)

    @classmethod
    def of(cls, *, warm: bool, inference_delay: int = 0, episode_start: bool = False) -> CallKind:
        if warm:
            return cls.WARM_PREFIX if inference_delay > 0 else cls.WARM
        return cls.FIRST if episode_start else cls.COLD


#: The wire spellings, in order (``geco_client.episode.CALL_KINDS`` spells the same).
CALL_KINDS: tuple[str, ...] = tuple(k.value for k in CallKind)


@dataclass(frozen=True)
class RowPlan:
    """One row of the optimisation: its budget, and whether it is the call's cold probe row
    (which starts from the call's own noise and only feeds the OOD score)."""

    max_steps: int
    tolerance: float
    probe: bool = False


@dataclass(frozen=True)
class WarmPrior:
    """A checked warm start: the robot's unexecuted actions ``[n, D]`` (robot units, a private
    float32 copy) and the d of them that execute while the call runs."""

    prev_actions: np.ndarray
    inference_delay: int = 0


@dataclass(frozen=True)
class CallPlan:
    """One planning call, fully decided. ``rows[0]`` is the call's own row; a probe row, when
    the model scores warm calls with one, follows it."""

    kind: CallKind
    seed: int
    rows: tuple[RowPlan, ...]
    score: ScoreRule
    #: The thresholds that set the reply's ``ood`` flag (those of the call's kind).
    calibration: OODConfig
    warm: WarmPrior | None = None

    @property
    def row_count(self) -> int:
        return len(self.rows)

    @property
    def max_steps(self) -> int:
        return self.rows[0].max_steps

    @property
    def tolerance(self) -> float:
        return self.rows[0].tolerance

    @property
    def probe(self) -> RowPlan | None:
        return next((r for r in self.rows if r.probe), None)
