"""How a planning call's OOD score is read from its rows: one rule per way, each a type.

A rule turns the call's finished row (and its cold probe row, when the plan has one) into the
``OODSignals`` that ``geco.ood.is_ood`` judges with the plan's calibration. Which rule a call
gets is the plan's decision (``GeCOPolicy.plan``): a cold GeCO call reads its own trace; a warm
call reads what ``sampler.warm_start.ood_score`` names; rectified flow scores with the
flow-matching-loss proxy, computed by its sampler.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from geco.config import OODConfig
from geco.ood import OODSignals, contrast_score, early_residual, ood_signals
from geco.sampler import RowResult


class ScoreRule(Protocol):
    @property
    def name(self) -> str:
        """The rule's name (``sampler.warm_start.ood_score`` spells the warm ones)."""
        ...

    @property
    def needs_probe(self) -> bool:
        """The rule reads a cold probe row's trace, so the plan must give the call one."""
        ...

    def signals(self, row: RowResult, probe: RowResult | None, cfg: OODConfig) -> OODSignals: ...


@dataclass(frozen=True)
class OwnTrace:
    """A cold call: the last field norm of its own descent, or, where the model serves the
    contrast (``ood.contrast``), the contrast of its early and final residuals."""

    name: str = "final_residual"
    needs_probe: bool = False

    def signals(self, row: RowResult, probe: RowResult | None, cfg: OODConfig) -> OODSignals:
        trace = row.residual_norms
        c = cfg.contrast
        score = (
            None if c is None else contrast_score(early_residual(trace, c.early_step), trace[-1], c)
        )
        return ood_signals(trace, cfg, score)


@dataclass(frozen=True)
class WarmFinalResidual:
    """A warm call's own final residual (it starts next to a zero of the field, so it
    separates little)."""

    name: str = "final_residual"
    needs_probe: bool = False

    def signals(self, row: RowResult, probe: RowResult | None, cfg: OODConfig) -> OODSignals:
        return ood_signals(row.residual_norms, cfg)


@dataclass(frozen=True)
class FirstResidual:
    """A warm call's field norm at its warm iterate: its first evaluation, free."""

    name: str = "first_residual"
    needs_probe: bool = False

    def signals(self, row: RowResult, probe: RowResult | None, cfg: OODConfig) -> OODSignals:
        return ood_signals(row.residual_norms[:1], cfg)


@dataclass(frozen=True)
class ProbeTrace:
    """A warm call scored by its cold probe row's trace, as the cold call would be."""

    name: str = "probe"
    needs_probe: bool = True

    def signals(self, row: RowResult, probe: RowResult | None, cfg: OODConfig) -> OODSignals:
        if probe is None:
            raise ValueError("the probe score needs the call's probe row")
        return ood_signals(probe.residual_norms, cfg)


@dataclass(frozen=True)
class WarmContrast:
    """A warm call's contrast: r_early from its cold probe row against r_late, the field norm
    at the warm iterate. Without a calibrated contrast it falls back to that norm alone."""

    name: str = "contrast"
    needs_probe: bool = True

    def signals(self, row: RowResult, probe: RowResult | None, cfg: OODConfig) -> OODSignals:
        if probe is None:
            raise ValueError("the contrast score needs the call's probe row")
        c = cfg.contrast
        score = None
        if c is not None:
            score = contrast_score(
                early_residual(probe.residual_norms, c.early_step), row.residual_norms[0], c
            )
        return ood_signals(row.residual_norms[:1], cfg, score)


@dataclass(frozen=True)
class FlowMatchingProxy:
    """Rectified flow: the flow-matching-loss proxy, one more field evaluation, computed by
    its sampler (``geco.sampler.fm_loss_proxy``)."""

    name: str = "fm_loss_proxy"
    needs_probe: bool = False

    def signals(self, row: RowResult, probe: RowResult | None, cfg: OODConfig) -> OODSignals:
        raise TypeError("rectified flow's proxy is computed by its sampler, not from a trace")


#: ``sampler.warm_start.ood_score`` → the rule of a warm GeCO call.
WARM_RULES: dict[str, ScoreRule] = {
    "contrast": WarmContrast(),
    "probe": ProbeTrace(),
    "first_residual": FirstResidual(),
    "final_residual": WarmFinalResidual(),
}
