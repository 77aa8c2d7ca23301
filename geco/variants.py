"""The method's variants as types with one interface: GeCO's descent and rectified flow's Euler.

A checkpoint's ``objective.kind`` picks its variant once (``variant_of``); everything that
differs between the two — default budgets, whether a call stops early, whether rows may join
mid-run, the probe row, the OOD score rule, the executor and the warm row — is asked of it,
so no caller branches on the kind.
"""

from __future__ import annotations

from typing import Protocol

from geco.config import GeCOConfig
from geco.execution import CallExecutor, DescentExecutor, EulerExecutor, Policy
from geco.plan import RowPlan
from geco.scores import WARM_RULES, FlowMatchingProxy, OwnTrace, ScoreRule


class Variant(Protocol):
    name: str
    #: A call has a convergence test and may stop before K_max (per-sample early exit).
    stops_early: bool
    #: A warm call descends from a warm iterate with its own row settings (``WarmRow``).
    warm_rows: bool
    #: Its sampler evaluates the stationary field ``f(x, s)`` (``GeCOPolicy.field``).
    stationary_field: bool

    def default_max_steps(self, cfg: GeCOConfig) -> int: ...

    def budget(
        self, cfg: GeCOConfig, max_steps: int | None, tolerance: float | None, warm: bool
    ) -> tuple[int, float]: ...

    def probe(self, cfg: GeCOConfig, max_steps: int, tolerance: float) -> RowPlan | None: ...

    def score_rule(self, cfg: GeCOConfig, warm: bool) -> ScoreRule: ...

    def executor(self, policy: Policy) -> CallExecutor: ...


class GeCODescent:
    """``a ← a − η_k f(a, s)`` until ``‖f‖ < τ`` or K_max (``geco.sampler``)."""

    name = "geco"
    stops_early = True
    warm_rows = True
    stationary_field = True

    def default_max_steps(self, cfg: GeCOConfig) -> int:
        return cfg.sampler.max_steps

    def budget(
        self, cfg: GeCOConfig, max_steps: int | None, tolerance: float | None, warm: bool
    ) -> tuple[int, float]:
        """What the call asked for, else its start kind's defaults: a warm call's are
        ``sampler.warm_start.max_steps`` / ``tolerance`` where set."""
        if warm:
            ws = cfg.sampler.warm_start
            max_steps = ws.max_steps if max_steps is None else max_steps
            tolerance = ws.tolerance if tolerance is None else tolerance
        return _filled(self, cfg, max_steps, tolerance)

    def probe(self, cfg: GeCOConfig, max_steps: int, tolerance: float) -> RowPlan | None:
        """A warm call's cold probe row, where its score rule reads one: the probe's own
        budget (``sampler.warm_start.probe``), or the call's when that is unset."""
        ws = cfg.sampler.warm_start
        if not WARM_RULES[ws.ood_score].needs_probe:
            return None
        if ws.probe.max_steps is None:
            return RowPlan(max_steps, tolerance, probe=True)
        return RowPlan(ws.probe.max_steps, ws.probe.tolerance, probe=True)

    def score_rule(self, cfg: GeCOConfig, warm: bool) -> ScoreRule:
        return WARM_RULES[cfg.sampler.warm_start.ood_score] if warm else OwnTrace()

    def executor(self, policy: Policy) -> CallExecutor:
        return DescentExecutor(policy)


class RectifiedFlowEuler:
    """The rectified-flow baseline: a fixed number of Euler steps N (``sampler.rf_steps``)."""

    name = "rf"
    stops_early = False
    warm_rows = False
    stationary_field = False

    def default_max_steps(self, cfg: GeCOConfig) -> int:
        return cfg.sampler.rf_steps

    def budget(
        self, cfg: GeCOConfig, max_steps: int | None, tolerance: float | None, warm: bool
    ) -> tuple[int, float]:
        return _filled(self, cfg, max_steps, tolerance)

    def probe(self, cfg: GeCOConfig, max_steps: int, tolerance: float) -> RowPlan | None:
        return None

    def score_rule(self, cfg: GeCOConfig, warm: bool) -> ScoreRule:
        return FlowMatchingProxy()

    def executor(self, policy: Policy) -> CallExecutor:
        return EulerExecutor(policy)


def _filled(
    variant: Variant, cfg: GeCOConfig, max_steps: int | None, tolerance: float | None
) -> tuple[int, float]:
    """(K_max, τ) with what is still unset taken from the variant's and sampler's defaults."""
    return (
        variant.default_max_steps(cfg) if max_steps is None else max_steps,
        cfg.sampler.tolerance if tolerance is None else tolerance,
    )


VARIANTS: dict[str, Variant] = {"geco": GeCODescent(), "rf": RectifiedFlowEuler()}


def variant_of(cfg: GeCOConfig) -> Variant:
    return VARIANTS[cfg.objective.kind]
