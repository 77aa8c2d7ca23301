"""What ``benchmarks.metaworld.warm`` measures, as typed values.

``WarmResults.to_json`` is the run's ``results.json``: ``design`` (each design table and the
choice its rule made), ``tables`` (cold vs warm, and by inference delay), ``compute`` (ms per
call) and ``meta``. Its ``design`` is what ``recipes.warm_defaults`` reads.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from geco.config import OODConfig
from geco.ood import auroc
from geco.sim.rollout import EpisodeResult


@dataclass(frozen=True)
class RowSummary:
    """One configuration's episodes: success (mean of per-task rates), NFE per call (all calls;
    warm calls), probe NFE, boundary jump, within-chunk step, and the per-call OOD AUROC and
    held-out success when held-out episodes ran (None otherwise)."""

    success: float
    per_task: dict[str, float]
    episodes: int
    calls: int
    mean_nfe: float
    mean_nfe_after_first: float  # nan without warm calls
    probe_nfe: float
    sequential_nfe: float  # max(action row, probe row) per call
    warm_fraction: float
    jump: float  # nan without hand-overs
    inner: float
    auroc: float | None = None
    ood_success: float | None = None

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        if self.auroc is None:  # no held-out episodes: neither key is written
            del out["auroc"], out["ood_success"]
        return out


def summarize(ids: Sequence[EpisodeResult], oods: Sequence[EpisodeResult]) -> RowSummary:
    """The ``RowSummary`` of MT10 episodes ``ids`` and held-out episodes ``oods``."""
    tasks = list(dict.fromkeys(e.task for e in ids))
    per_task = {t: float(np.mean([e.success for e in ids if e.task == t])) for t in tasks}
    nfe = [n for e in ids for n in e.nfe]
    later = [n for e in ids for n in e.nfe[1:]]
    jumps = [j for e in ids for j in e.jumps]
    pairs = sum(e.inner_pairs for e in ids)
    scores = ([s for e in ids for s in e.scores], [s for e in oods for s in e.scores])
    return RowSummary(
        success=float(np.mean(list(per_task.values()))),
        per_task=per_task,
        episodes=len(ids),
        calls=len(nfe),
        mean_nfe=float(np.mean(nfe)),
        mean_nfe_after_first=float(np.mean(later)) if later else float("nan"),
        probe_nfe=float(np.mean([n for e in ids for n in e.probe_nfe])),
        sequential_nfe=float(
            np.mean([max(a, b) for e in ids for a, b in zip(e.nfe, e.probe_nfe, strict=True)])
        ),
        warm_fraction=sum(e.warm for e in ids) / max(len(nfe), 1),
        jump=float(np.mean(jumps)) if jumps else float("nan"),
        inner=sum(e.inner_jump_sum for e in ids) / max(pairs, 1),
        auroc=auroc(*scores) if oods else None,
        ood_success=float(np.mean([e.success for e in oods])) if oods else None,
    )


@dataclass(frozen=True)
class OodRow:
    """One candidate OOD score of a warm call: its per-call AUROC, the evaluations it adds per
    call, and how it is served (``(ood_score, probe steps)``; None: not servable)."""

    auroc: float
    extra_nfe: float
    serve: tuple[str, int | None] | None = None


@dataclass(frozen=True)
class OodDesign:
    """The OOD stage of the design: each candidate score and the one chosen, with the
    thresholds calibrated for warm calls."""

    rows: dict[str, OodRow]
    chosen: str
    ood_score: str
    probe_budget: int
    warm_ood: OODConfig


@dataclass(frozen=True)
class Design:
    """Stage 1: each design table (name → row) and what its rule chose. ``warm_start`` is the
    chosen ``sampler.warm_start`` changes (a config blob); ``ood_score``, ``probe_budget`` and
    ``warm_ood`` are what the checkpoint serves, ``design_probe_budget`` the probe this stage
    chose, and ``contrast_served`` marks a checkpoint whose calibrated contrast score replaced
    this stage's OOD choice."""

    cold: RowSummary
    iterate: dict[str, RowSummary]
    chosen_iterate: str
    overlap: dict[str, RowSummary]
    chosen_overlap: str
    hold: dict[str, RowSummary]
    chosen_hold: str
    hold_delay: int
    budget: dict[str, RowSummary]
    chosen_budget: str
    warm_budget: tuple[int | None, float | None]  # (K_max, τ) of warm calls; None: default
    rf_cold: RowSummary
    rf: dict[str, RowSummary]
    chosen_rf: str
    rf_start_time: float
    warm_start: dict[str, Any]
    ood_rows: dict[str, OodRow]
    chosen_ood: str
    ood_score: str
    probe_budget: int
    warm_ood: OODConfig  # thresholds of warm calls' score
    design_probe_budget: int
    contrast_served: bool = False

    def to_json(self) -> dict[str, Any]:
        def rows(table: dict[str, RowSummary]) -> dict[str, Any]:
            return {k: s.to_json() for k, s in table.items()}

        out = {
            "cold": self.cold.to_json(),
            "iterate": rows(self.iterate),
            "chosen_iterate": self.chosen_iterate,
            "overlap": rows(self.overlap),
            "chosen_overlap": self.chosen_overlap,
            "hold": rows(self.hold),
            "chosen_hold": self.chosen_hold,
            "hold_delay": self.hold_delay,
            "budget": rows(self.budget),
            "chosen_budget": self.chosen_budget,
            "warm_budget": self.warm_budget,
            "rf_cold": self.rf_cold.to_json(),
            "rf": rows(self.rf),
            "chosen_rf": self.chosen_rf,
            "rf_start_time": self.rf_start_time,
            "warm_start": self.warm_start,
            "ood_rows": {k: asdict(r) for k, r in self.ood_rows.items()},
            "chosen_ood": self.chosen_ood,
            "ood_score": self.ood_score,
            "probe_budget": self.probe_budget,
            "warm_ood": self.warm_ood.model_dump(mode="json"),
            "design_probe_budget": self.design_probe_budget,
        }
        return out | ({"contrast_served": True} if self.contrast_served else {})


@dataclass(frozen=True)
class WarmTables:
    """Stages 2 and 3: the cold-vs-warm rows, and per inference delay d its rows."""

    main: dict[str, RowSummary]
    delay: dict[int, dict[str, RowSummary]]

    def to_json(self) -> dict[str, Any]:
        return {
            "main": {k: s.to_json() for k, s in self.main.items()},
            "delay": {
                d: {k: s.to_json() for k, s in rows.items()} for d, rows in self.delay.items()
            },
        }


@dataclass(frozen=True)
class CallTiming:
    """One mode's in-process calls: how many, their milliseconds, NFE of the action row and
    rows evaluated (action + probe) per call."""

    calls: int
    mean_ms: float
    p50_ms: float
    p99_ms: float
    mean_nfe: float
    rows_evaluated: float


@dataclass(frozen=True)
class Compute:
    """Stage 4: per mode its call timings, and one field evaluation's ms for 1 and 2 rows."""

    modes: dict[str, CallTiming]
    field_ms_batch1: float
    field_ms_batch2: float

    def to_json(self) -> dict[str, Any]:
        return {
            **{k: asdict(t) for k, t in self.modes.items()},
            "field_ms_batch1": self.field_ms_batch1,
            "field_ms_batch2": self.field_ms_batch2,
        }


@dataclass(frozen=True)
class WarmMeta:
    """How the run was made: command, seconds, machine, the checkpoints and their defaults."""

    command: str
    seconds: float
    machine: str
    geco: str
    rf: str
    geco_note: str
    same_stats: bool  # RF's normalisation statistics are the GeCO checkpoint's
    k_max: int
    tau: float


@dataclass(frozen=True)
class WarmResults:
    """The whole run; ``to_json`` is its ``results.json``."""

    design: Design
    tables: WarmTables
    compute: Compute
    meta: WarmMeta

    def to_json(self) -> dict[str, Any]:
        return {
            "design": self.design.to_json(),
            "tables": self.tables.to_json(),
            "compute": self.compute.to_json(),
            "meta": asdict(self.meta),
        }
