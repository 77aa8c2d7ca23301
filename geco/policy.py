"""The policy: a checkpoint behind ``infer(requests)``, in robot units.

This module holds ``PolicyRequest`` (one planning call: an observation and optional K_max,
τ, seed and warm start), ``PolicyOutput`` (actions, NFE, convergence, OOD score and flag, the
seed used, the residual trace and OOD signals) and ``GeCOPolicy``, built from a config and model
or ``from_checkpoint``.

Every call is planned first: ``plan(request)`` validates the warm start, fills the defaults of
the call's kind and returns a ``geco.plan.CallPlan`` (its rows and budgets, its OOD score rule,
the calibration that judges it). ``infer`` and the server's scheduler both execute plans
through an ``executor()`` (``geco.execution``); the method's variant (``geco.variants``: GeCO's
descent or rectified flow's Euler steps) decides what differs between the two.

The pieces an executor is made of stay public: ``prepare`` / ``encode_prepared`` (the
condition, once per call), ``initial_noise`` (a call's own noise from its seed), ``warm_start``
(the robot's unexecuted actions as the row's initial iterate and ``WarmRow``: schedule offset,
held prefix, soft prior, as ``sampler.warm_start`` says), ``outputs`` (finished rows to
outputs: one unnormalisation for all, the held prefix copied bit for bit, the plan's score rule
and calibration) and ``sample_rf``.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from geco.checkpoint import load_model
from geco.config import GeCOConfig, OODConfig
from geco.errors import ObservationError
from geco.execution import CallExecutor, PolicyOutput, WarmStart
from geco.model import GeCOModel
from geco.networks.frozen import frozen_field
from geco.networks.graphs import GraphedField
from geco.normalization import Normalizer
from geco.observation import ObservationPreparer
from geco.ood import is_ood
from geco.plan import CallKind, CallPlan, RowPlan, WarmPrior
from geco.sampler import (
    Field,
    GeCOOptimization,
    RowResult,
    WarmRow,
    float32_schedule,
    fm_loss_proxy,
    rf_euler_sample,
    rf_euler_warm,
)
from geco.scores import ProbeTrace
from geco.variants import variant_of
from geco_client.wire import MAX_SEED


@dataclass(frozen=True)
class PolicyRequest:
    """One planning call. ``None`` parameters take the checkpoint's sampler defaults."""

    observation: Mapping[str, Any]
    max_steps: int | None = None
    tolerance: float | None = None
    seed: int | None = None
    #: The robot's current chunk's actions not yet executed when ``observation`` was taken
    #: (``[n, D]`` robot units, 1 ≤ n ≤ horizon): the prior for the new chunk's first n.
    prev_actions: np.ndarray | None = None
    #: d: how many of ``prev_actions`` execute while this call runs; the output's first d
    #: actions are exactly ``prev_actions[:d]``.
    inference_delay: int = 0
    #: The call is an episode's first (a cold call; its kind is ``first``, not ``cold``).
    episode_start: bool = False


class GeCOPolicy:
    """``cuda_graphs``: replay the GeCO step's field from CUDA graphs (``GraphedField``);
    ``None`` means on exactly when the device is CUDA. It has no effect on the CPU.
    ``freeze_field``: on the CPU, evaluate the field as one traced and frozen graph
    (``geco.networks.frozen``; the same output bit for bit). It copies the weights, so only a
    policy whose model is not trained further may freeze: ``from_checkpoint`` does."""

    def __init__(
        self,
        cfg: GeCOConfig,
        model: GeCOModel,
        device: str | torch.device = "cpu",
        cuda_graphs: bool | None = None,
        freeze_field: bool = False,
    ):
        self.cfg = cfg  # also sets what is derived from its objective and sampler
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.normalizer = Normalizer(cfg.normalization)
        self.preparer = ObservationPreparer(cfg.observation, self.normalizer, cfg.encoder)
        self.rows_evaluated = 0  # network rows evaluated by sampling, Σ NFE
        use_graphs = self.device.type == "cuda" if cuda_graphs is None else cuda_graphs
        self.field: Field = self.model.geco_field
        if use_graphs:
            self.field = GraphedField(self.model.geco_field)
        elif freeze_field and self.device.type == "cpu" and self.variant.stationary_field:
            x_shape = (cfg.action.horizon, cfg.action.dim)
            cond_shape = (self.model.encoder.num_tokens, cfg.encoder.embed_dim)
            frozen = frozen_field(self.model.geco_field, self.model, x_shape, cond_shape)
            self.field = frozen if frozen is not None else self.field

    @property
    def cfg(self) -> GeCOConfig:
        return self._cfg

    @cfg.setter
    def cfg(self, cfg: GeCOConfig) -> None:
        """A new config (a benchmark may swap the sampler's settings) renews what is derived
        from it here: the variant, the float32 schedule and the soft-pull weights."""
        self._cfg = cfg
        self.variant = variant_of(cfg)
        self.step_sizes = float32_schedule(cfg.sampler.step_sizes)  # η_k, once per config
        self._soft_weight_cache: dict[tuple[int, int], Tensor] = {}

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike[str],
        device: str | torch.device = "cpu",
        freeze_field: bool = True,
    ) -> GeCOPolicy:
        """A trained checkpoint, for inference (its field frozen on the CPU unless told)."""
        cfg, model = load_model(path, device)
        return cls(cfg, model, device, freeze_field=freeze_field)

    @property
    def default_max_steps(self) -> int:
        """K_max for GeCO; the fixed Euler step count N for rectified flow."""
        return self.variant.default_max_steps(self.cfg)

    # --- planning -------------------------------------------------------------------------

    def plan(self, request: PolicyRequest) -> CallPlan:
        """The call's plan: its kind, rows and budgets, seed, score rule and calibration.
        ``ObservationError`` names a bad ``prev_actions`` or ``inference_delay``; the
        observation itself is checked by ``prepare``."""
        prior = None
        if request.prev_actions is not None:
            checked = self.check_warm_start(request.prev_actions, request.inference_delay)
            prior = WarmPrior(checked, int(request.inference_delay))
        elif request.inference_delay:
            raise ObservationError(
                "inference_delay",
                "needs 'prev_actions': the actions that execute while this call runs",
            )
        warm = prior is not None
        kind = CallKind.of(
            warm=warm,
            inference_delay=prior.inference_delay if prior is not None else 0,
            episode_start=request.episode_start,
        )
        max_steps, tolerance = self.variant.budget(
            self.cfg, request.max_steps, request.tolerance, warm
        )
        rows: tuple[RowPlan, ...] = (RowPlan(max_steps, tolerance),)
        probe = self.variant.probe(self.cfg, max_steps, tolerance) if warm else None
        if probe is not None:
            rows += (probe,)
        seed = request.seed if request.seed is not None else secrets.randbelow(MAX_SEED)
        return CallPlan(
            kind=kind,
            seed=seed,
            rows=rows,
            score=self.variant.score_rule(self.cfg, warm),
            calibration=self.calibration(kind),
            warm=prior,
        )

    def calibration(self, kind: CallKind) -> OODConfig:
        """The thresholds that set the ``ood`` flag of a call of ``kind``: the checkpoint's
        ``ood`` for cold calls; for warm ones ``sampler.warm_start.ood``, else the cold
        thresholds where the warm score is the cold probe's, else none (never flagged)."""
        if not kind.warm:
            return self.cfg.ood
        ws = self.cfg.sampler.warm_start
        if ws.ood is not None:
            return ws.ood
        rule = self.variant.score_rule(self.cfg, warm=True)
        cold_probe = isinstance(rule, ProbeTrace) and ws.probe.max_steps is None
        return self.cfg.ood if cold_probe else OODConfig()

    def executor(self) -> CallExecutor:
        """A fresh executor of this policy's plans (``geco.execution``)."""
        return self.variant.executor(self)

    # --- pieces ---------------------------------------------------------------------------

    def prepare(self, observations: Sequence[Mapping[str, Any]]) -> dict[str, Tensor]:
        """Validate raw observations (``ObservationError`` names a bad key) into CPU tensors."""
        return self.preparer.prepare(observations)

    @torch.inference_mode()
    def encode_prepared(self, batch: Mapping[str, Tensor]) -> Tensor:
        """The condition ``[B, N, E]`` of prepared observations, once per planning call."""
        return self.model.encode({k: v.to(self.device) for k, v in batch.items()})

    def encode(self, observations: Sequence[Mapping[str, Any]]) -> Tensor:
        return self.encode_prepared(self.prepare(observations))

    def initial_noise(self, seed: int) -> Tensor:
        """a⁽⁰⁾ ~ N(0, I) ``[T_a, d_a]`` from the request's own seed, drawn on the CPU so the
        same seed gives the same actions on any device and in any batch."""
        generator = torch.Generator().manual_seed(seed)
        shape = (self.cfg.action.horizon, self.cfg.action.dim)
        return torch.randn(shape, generator=generator).to(self.device)

    def optimization(self) -> GeCOOptimization:
        """A bare descent over this policy's field and schedule (rows joined by hand)."""
        return GeCOOptimization(self.field, self.step_sizes)

    def check_warm_start(self, prev_actions: Any, inference_delay: int = 0) -> np.ndarray:
        """``prev_actions`` as a float32 ``[n, D]`` copy, or ``ObservationError`` naming
        ``prev_actions`` or ``inference_delay`` (0 ≤ d ≤ min(n, steps_per_call))."""
        horizon, dim = self.cfg.action.horizon, self.cfg.action.dim
        spc = self.cfg.action.steps_per_call
        key = "prev_actions"
        try:
            raw = np.asarray(prev_actions)
        except Exception as exc:  # ragged lists and the like
            raise ObservationError(key, f"not a numeric array ({type(exc).__name__})") from exc
        if raw.dtype == object or not (
            np.issubdtype(raw.dtype, np.number) or raw.dtype == np.bool_
        ):
            raise ObservationError(key, f"expected a numeric [n, {dim}] array, got {raw.dtype}")
        if raw.dtype == np.bool_ or np.issubdtype(raw.dtype, np.complexfloating):
            raise ObservationError(key, f"expected real numbers, got {raw.dtype}")
        if raw.ndim != 2:
            raise ObservationError(
                key, f"expected a 2-D array [n, {dim}] (n ≤ horizon {horizon}), got {raw.shape}"
            )
        n, d_a = raw.shape
        if d_a != dim:
            raise ObservationError(key, f"expected {dim} values per action, got shape {raw.shape}")
        if not 1 <= n <= horizon:
            raise ObservationError(key, f"expected 1 ≤ n ≤ horizon {horizon} actions, got n = {n}")
        actions = np.array(raw, dtype=np.float32)  # a copy: the caller's buffer may change
        if not np.isfinite(actions).all():
            raise ObservationError(key, "contains non-finite values (NaN or ±inf)")
        if isinstance(inference_delay, bool) or not isinstance(inference_delay, (int, np.integer)):
            raise ObservationError(
                "inference_delay", f"expected an integer, got {type(inference_delay).__name__}"
            )
        d = int(inference_delay)
        if d < 0:
            raise ObservationError("inference_delay", f"must be ≥ 0, got {d}")
        if d > n:
            raise ObservationError(
                "inference_delay", f"must be ≤ n = {n} (the prev_actions given), got {d}"
            )
        if d > spc:
            raise ObservationError("inference_delay", f"must be ≤ steps_per_call = {spc}, got {d}")
        return actions

    def warm_start(self, prior: WarmPrior, seed: int, noise: Tensor | None = None) -> WarmStart:
        """The initial iterate and sampler settings of a warm row.

        ``x0[:n]`` is ``prev_actions`` normalised; past n it is extended as
        ``sampler.warm_start.extension`` says (``noise``: the call's own, drawn from ``seed``
        when not given; for rectified flow ``x0`` is the clean prior of its SDEdit start, see
        ``sample_rf``)."""
        ws = self.cfg.sampler.warm_start
        horizon = self.cfg.action.horizon
        prev_actions, d = prior.prev_actions, prior.inference_delay
        prev = torch.from_numpy(np.ascontiguousarray(prev_actions, dtype=np.float32))
        n = prev.shape[0]
        x0 = torch.empty(horizon, self.cfg.action.dim)
        x0[:n] = self.normalizer.normalize_actions(prev)
        if n < horizon:
            if ws.extension == "repeat":
                x0[n:] = x0[n - 1]
            elif ws.extension == "zero":
                x0[n:] = self.normalizer.normalize_actions(torch.zeros(1, prev.shape[1]))
            else:
                noise = self.initial_noise(seed) if noise is None else noise
                x0[n:] = noise.cpu()[n:]
        if not self.variant.warm_rows:
            return WarmStart(prev_actions, d, x0.to(self.device), None)
        frozen = d if ws.hold == "frozen" else 0
        prior_x = weights = None
        if ws.overlap == "hard":
            frozen = max(d, min(n, horizon - 1))
        elif ws.overlap == "soft" and n > d and ws.soft_weight > 0:
            weights = self._soft_weights(n, d)
            prior_x = x0.clone()
        row = WarmRow(
            offset=ws.offset,
            frozen=frozen,
            prior=prior_x,
            weights=weights,
            step_sizes=ws.step_sizes,
            secant=ws.secant,
            measure_from=d,
        )
        return WarmStart(prev_actions, d, x0.to(self.device), row)

    def _soft_weights(self, n: int, d: int) -> Tensor:
        """The soft pull's weights ``[T]`` of a warm row with n actions given, d held: RTC's
        soft mask over the overlap after the prefix, the prefix pulled as hard as the first
        (``hold = output``) or not at all. Made once per (n, d); never written to."""
        weights = self._soft_weight_cache.get((n, d))
        if weights is None:
            ws = self.cfg.sampler.warm_start
            weights = torch.zeros(self.cfg.action.horizon)
            weights[d:n] = ws.soft_weight * soft_mask(n - d)
            if ws.hold == "output":  # the prefix descends too: pull it as hard as the first
                weights[:d] = ws.soft_weight
            self._soft_weight_cache[(n, d)] = weights
        return weights

    def outputs(
        self,
        plans: Sequence[CallPlan],
        rows: Sequence[RowResult],
        warm: Sequence[WarmStart | None],
        probes: Sequence[RowResult | None],
    ) -> list[PolicyOutput]:
        """Outputs of finished calls: one unnormalisation and one host copy for all of them
        (a server's worker finishes several calls per step; each torch op is a GIL hand-off).

        A warm call's first d actions become ``prev_actions[:d]`` exactly. Each call's OOD
        signals come from its plan's score rule (``probes[i]``: its cold probe row, if it had
        one), judged by its plan's calibration."""
        if not rows:
            return []
        stacked = torch.stack([row.actions for row in rows]).float()
        robot = self.normalizer.unnormalize_actions(stacked).cpu().numpy().astype(np.float32)
        outputs = []
        for plan, row, actions, w, probe in zip(plans, rows, robot, warm, probes, strict=True):
            if w is not None and w.inference_delay:
                actions[: w.inference_delay] = w.prev_actions[: w.inference_delay]
            signals = plan.score.signals(row, probe, plan.calibration)
            outputs.append(
                PolicyOutput(
                    actions=actions,
                    nfe=row.nfe,
                    converged=row.converged,
                    ood_score=signals.score,
                    ood=is_ood(signals, plan.calibration),
                    seed=plan.seed,
                    residual_norms=row.residual_norms,
                    signals=signals,
                    warm_started=w is not None,
                    probe_nfe=probe.nfe if probe is not None else 0,
                    probe_residual_norms=probe.residual_norms if probe is not None else (),
                    kind=plan.kind,
                )
            )
        return outputs

    # --- the simple path -----------------------------------------------------------------

    @torch.inference_mode()
    def infer(self, requests: Sequence[PolicyRequest]) -> list[PolicyOutput]:
        """Plan and execute a batch of requests; rows keep their own K_max, τ, seed and warm
        start, and a warm call's probe row shares every field evaluation with the others."""
        plans = [self.plan(r) for r in requests]
        batch = self.prepare([r.observation for r in requests])
        executor = self.executor()
        executor.join(list(enumerate(plans)), batch)
        answers: dict[Any, PolicyOutput] = {}
        while executor.active_rows:
            answers.update(executor.step())
        return [answers[i] for i in range(len(requests))]

    @torch.inference_mode()
    def sample_rf(
        self,
        x0: Tensor,
        cond: Tensor,
        steps: Sequence[int],
        seeds: Sequence[int],
        warm: Sequence[WarmStart | None] | None = None,
    ) -> list[PolicyOutput]:
        """Rectified-flow baseline for prepared rows: Euler over each row's fixed step count.

        Every row of one Euler pass takes the same N, so rows asking for different counts are
        sampled in groups. The OOD score is the flow-matching-loss proxy (one more evaluation).
        A warm row (``warm[i]``, SDEdit-style; ``x0[i]`` its clean prior p) starts at
        t₀ = ``rf_start_time`` rounded to the N-step grid, from ``(1−t₀)·p + t₀·ε``, and runs
        the remaining steps; its held prefix is re-imposed at each step's noise level
        (replacement inpainting) and copied exactly at the end.
        """
        warm = warm if warm is not None else [None] * len(steps)
        t0 = self.cfg.sampler.warm_start.rf_start_time
        groups: dict[tuple[int, int], list[int]] = {}
        for i, (n, w) in enumerate(zip(steps, warm, strict=True)):
            skip = 0 if w is None else min(n - 1, max(0, round(n * (1.0 - t0))))
            groups.setdefault((n, skip), []).append(i)
        outputs: dict[int, PolicyOutput] = {}
        for (n, skip), index in sorted(groups.items()):
            sel = torch.tensor(index, device=self.device)
            if skip == 0 and all(warm[i] is None for i in index):
                actions = rf_euler_sample(self.model.rf_field, x0[sel], cond[sel], n)
            else:
                noise = torch.stack([self.initial_noise(seeds[i]) for i in index])
                held = [w.inference_delay if (w := warm[i]) is not None else 0 for i in index]
                actions = rf_euler_warm(
                    self.model.rf_field, x0[sel], cond[sel], n, skip, noise, held
                )
            self.rows_evaluated += (n - skip) * len(index)
            proxy_noise = torch.stack([self.initial_noise(seeds[i] ^ 0x5EED) for i in index])
            proxy = fm_loss_proxy(
                self.model.rf_field, actions, cond[sel], proxy_noise, self.cfg.sampler.rf_proxy_time
            ).tolist()
            robot = self.normalizer.unnormalize_actions(actions).cpu().numpy().astype(np.float32)
            threshold = self.cfg.ood.score_threshold
            for j, i in enumerate(index):
                w = warm[i]
                if w is not None and w.inference_delay:
                    robot[j, : w.inference_delay] = w.prev_actions[: w.inference_delay]
                outputs[i] = PolicyOutput(
                    actions=robot[j],
                    nfe=n - skip,
                    converged=False,
                    ood_score=float(proxy[j]),
                    ood=threshold is not None and proxy[j] > threshold,
                    seed=seeds[i],
                    warm_started=w is not None,
                )
        return [outputs[i] for i in range(len(steps))]


def soft_mask(length: int) -> Tensor:
    """RTC's soft-mask weights over the ``length`` overlap actions after the held prefix:
    ``c_i (e^{c_i} − 1)/(e − 1)`` with ``c_i = (length − i)/(length + 1)``, decaying from
    near 1 to near 0 (real-time chunking, Black et al., 2025, arXiv 2506.07339)."""
    c = (length - torch.arange(length, dtype=torch.float32)) / (length + 1)
    return c * torch.expm1(c) / float(np.e - 1)
