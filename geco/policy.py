"""The policy: a checkpoint behind ``infer(requests)``, in robot units.

This module holds ``InferenceRequest`` (one planning call: an observation and optional
K_max, τ and seed), ``PolicyOutput`` (actions, NFE, convergence, OOD score and flag, the seed
used, the residual trace and OOD signals) and ``GeCOPolicy``, built from a config and model or
``from_checkpoint``. The policy validates and normalises observations (``ObservationPreparer``,
prompt lookup included), draws each request's initial noise from its own seed, picks the
sampler (the GeCO descent, its field replayed from CUDA graphs on a GPU, or rectified-flow
Euler steps), unnormalises the actions and sets the OOD flag; the math lives in
``geco.sampler`` and ``geco.ood``.

``infer`` is the simple path. The pieces it is made of are public so a server scheduler can
interleave rows of many requests in one ``GeCOOptimization``: ``prepare`` and
``encode_prepared`` (or ``encode``, both at once), ``resolve`` (a request's K_max, τ, seed),
``initial_noise``, ``optimization``, ``finish`` / ``finish_rows`` (finished rows to outputs),
and ``sample_rf`` for rectified-flow checkpoints.

Warm starts (``InferenceRequest.prev_actions`` / ``inference_delay``, checked by
``check_warm_start``): ``warm_start`` turns the robot's unexecuted actions into the row's
initial iterate and its ``WarmRow`` (schedule offset, frozen prefix, soft prior) as the
checkpoint's ``sampler.warm_start`` says. A warm call's OOD score is, by ``ood_score``, the
field norm at the warm iterate (its first evaluation: the default, free), the final residual
of a cold probe row (``probe_row``) or its own final residual (which starts next to a zero of
the field and separates little); ``finish_rows`` copies ``prev_actions[:d]`` into the output
bit for bit after unnormalisation.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from geco.checkpoint import load_model
from geco.config import GeCOConfig, OODConfig
from geco.errors import ObservationError
from geco.model import GeCOModel
from geco.networks.graphs import GraphedField
from geco.normalization import Normalizer
from geco.observation import ObservationPreparer
from geco.ood import OODSignals, contrast_score, early_residual, is_ood, ood_signals
from geco.sampler import (
    GeCOOptimization,
    RowResult,
    WarmRow,
    fm_loss_proxy,
    rf_euler_sample,
    rf_euler_warm,
)

MAX_SEED = 2**63 - 1


@dataclass(frozen=True)
class InferenceRequest:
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


@dataclass(frozen=True)
class WarmStart:
    """A checked warm start, ready for the sampler: ``x0`` ``[T, D]`` normalised (GeCO's
    initial iterate; rectified flow's clean prior), ``row`` (``WarmRow`` for GeCO, ``None``
    for rectified flow), and what ``finish_rows`` needs."""

    prev_actions: np.ndarray  # [n, D] float32, robot units (a private copy)
    inference_delay: int
    x0: Tensor  # prev_actions normalised and extended to the horizon
    row: WarmRow | None


@dataclass(frozen=True)
class PolicyOutput:
    actions: np.ndarray  # [T_a, d_a] float32, robot units
    nfe: int  # field evaluations this call's sampling used
    converged: bool  # ‖f‖ fell below τ (always False for rectified flow: it has no such test)
    ood_score: float  # GeCO: ‖f(â, s)‖₂; rectified flow: the flow-matching-loss proxy
    ood: bool
    seed: int
    residual_norms: tuple[float, ...] = field(default=())
    signals: OODSignals | None = None
    warm_started: bool = False  # the descent started from prev_actions, not from noise
    #: Field evaluations of the cold probe row of a warm call (0: none). Not in ``nfe``: the
    #: probe runs beside the warm row in the same batch; ``ood_score`` and ``signals`` are its.
    probe_nfe: int = 0
    probe_residual_norms: tuple[float, ...] = field(default=())  # the probe row's r_k


class GeCOPolicy:
    """``cuda_graphs``: replay the GeCO step's field from CUDA graphs (``GraphedField``);
    ``None`` means on exactly when the device is CUDA. It has no effect on the CPU."""

    def __init__(
        self,
        cfg: GeCOConfig,
        model: GeCOModel,
        device: str | torch.device = "cpu",
        cuda_graphs: bool | None = None,
    ):
        self.cfg = cfg
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.normalizer = Normalizer(cfg.normalization)
        self.preparer = ObservationPreparer(cfg.observation, self.normalizer, cfg.encoder)
        self.rows_evaluated = 0  # network rows evaluated by sampling, Σ NFE
        use_graphs = self.device.type == "cuda" if cuda_graphs is None else cuda_graphs
        self._field = GraphedField(self.model.geco_field) if use_graphs else self.model.geco_field

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike[str], device: str | torch.device = "cpu"
    ) -> GeCOPolicy:
        cfg, model = load_model(path, device)
        return cls(cfg, model, device)

    @property
    def default_max_steps(self) -> int:
        """K_max for GeCO; the fixed Euler step count N for rectified flow."""
        if self.cfg.objective.kind == "rf":
            return self.cfg.sampler.rf_steps
        return self.cfg.sampler.max_steps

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
        return GeCOOptimization(self._field, self.cfg.sampler.step_sizes)

    def budget(
        self, max_steps: int | None, tolerance: float | None, warm: bool
    ) -> tuple[int, float]:
        """(K_max, τ) of a call: what it asked for, else the defaults of its start kind (a
        GeCO warm call's are ``sampler.warm_start.max_steps`` / ``tolerance`` where set)."""
        ws = self.cfg.sampler.warm_start
        if warm and self.cfg.objective.kind == "geco":
            max_steps = ws.max_steps if max_steps is None else max_steps
            tolerance = ws.tolerance if tolerance is None else tolerance
        if max_steps is None:
            max_steps = self.default_max_steps
        if tolerance is None:
            tolerance = self.cfg.sampler.tolerance
        return max_steps, tolerance

    def resolve(self, request: InferenceRequest) -> tuple[int, float, int]:
        """(K_max, τ, seed) of a request, defaults filled in."""
        warm = request.prev_actions is not None
        max_steps, tolerance = self.budget(request.max_steps, request.tolerance, warm)
        seed = request.seed if request.seed is not None else secrets.randbelow(MAX_SEED)
        return max_steps, tolerance, seed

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

    def warm_start(self, prev_actions: np.ndarray, inference_delay: int, seed: int) -> WarmStart:
        """The initial iterate and sampler settings of a warm row (``prev_actions`` checked).

        ``x0[:n]`` is ``prev_actions`` normalised; past n it is extended as
        ``sampler.warm_start.extension`` says (for rectified flow this is the clean prior of
        its SDEdit start, see ``sample_rf``)."""
        ws = self.cfg.sampler.warm_start
        horizon = self.cfg.action.horizon
        prev = torch.from_numpy(np.ascontiguousarray(prev_actions, dtype=np.float32))
        n, d = prev.shape[0], int(inference_delay)
        noise = self.initial_noise(seed).cpu()
        x0 = torch.empty(horizon, self.cfg.action.dim)
        x0[:n] = self.normalizer.normalize_actions(prev)
        if n < horizon:
            if ws.extension == "repeat":
                x0[n:] = x0[n - 1]
            elif ws.extension == "zero":
                x0[n:] = self.normalizer.normalize_actions(torch.zeros(1, prev.shape[1]))
            else:
                x0[n:] = noise[n:]
        if self.cfg.objective.kind == "rf":
            return WarmStart(prev_actions, d, x0.to(self.device), None)
        frozen = d if ws.hold == "frozen" else 0
        prior = weights = None
        if ws.overlap == "hard":
            frozen = max(d, min(n, horizon - 1))
        elif ws.overlap == "soft" and n > d and ws.soft_weight > 0:
            weights = torch.zeros(horizon)
            weights[d:n] = ws.soft_weight * soft_mask(n - d)
            if ws.hold == "output":  # the prefix descends too: pull it as hard as the first
                weights[:d] = ws.soft_weight
            prior = x0.clone()
        row = WarmRow(
            offset=ws.offset,
            frozen=frozen,
            prior=prior,
            weights=weights,
            step_sizes=ws.step_sizes,
            secant=ws.secant,
            measure_from=d,
        )
        return WarmStart(prev_actions, d, x0.to(self.device), row)

    def probe_row(self, max_steps: int, tolerance: float) -> tuple[int, float] | None:
        """(K_max, τ) of a warm call's cold probe row, or None without one. The probe starts
        from the request's own noise (``initial_noise(seed)``), as the cold call would."""
        ws = self.cfg.sampler.warm_start
        if ws.ood_score not in ("probe", "contrast") or self.cfg.objective.kind == "rf":
            return None
        if ws.probe.max_steps is None:
            return max_steps, tolerance
        return ws.probe.max_steps, ws.probe.tolerance

    @property
    def warm_ood(self) -> OODConfig:
        """The thresholds that judge a warm call's OOD score (``sampler.warm_start.ood``)."""
        ws = self.cfg.sampler.warm_start
        if ws.ood is not None:
            return ws.ood
        cold_probe = ws.ood_score == "probe" and ws.probe.max_steps is None
        return self.cfg.ood if cold_probe else OODConfig()

    def warm_residuals(self, row: RowResult, probe: RowResult | None) -> tuple[float, ...]:
        """The residual trace a warm call's OOD signals are read from (see ``ood_score``)."""
        kind = self.cfg.sampler.warm_start.ood_score
        if kind == "probe" and probe is not None:
            return probe.residual_norms
        if kind in ("first_residual", "contrast"):
            return row.residual_norms[:1]
        return row.residual_norms

    def contrast(
        self, cfg: OODConfig, row: RowResult, probe: RowResult | None, warm: bool
    ) -> float | None:
        """The served contrast score (``ood.contrast``), or None when the model serves the
        plain norm. A cold call reads r_early and r_final from its own trace; a warm call
        r_early from its cold probe row and r_late at the warm iterate."""
        c = cfg.contrast
        if c is None:
            return None
        if not warm:
            trace = row.residual_norms
            return contrast_score(early_residual(trace, c.early_step), trace[-1], c)
        if probe is None or self.cfg.sampler.warm_start.ood_score != "contrast":
            return None
        early = early_residual(probe.residual_norms, c.early_step)
        return contrast_score(early, row.residual_norms[0], c)

    def finish(self, row: RowResult, seed: int) -> PolicyOutput:
        return self.finish_rows([row], [seed])[0]

    def finish_rows(
        self,
        rows: Sequence[RowResult],
        seeds: Sequence[int],
        warm: Sequence[WarmStart | None] | None = None,
        probes: Sequence[RowResult | None] | None = None,
    ) -> list[PolicyOutput]:
        """Outputs of finished rows: one unnormalisation and one host copy for all of them
        (a server's worker finishes several rows per step; each torch op is a GIL hand-off).

        ``warm[i]``: row i was warm-started; its first d actions become ``prev_actions[:d]``
        exactly and its OOD signals come from ``warm_residuals`` (``probes[i]``: its cold
        probe row, if it had one), judged by ``warm_ood``."""
        if not rows:
            return []
        stacked = torch.stack([row.actions for row in rows]).float()
        robot = self.normalizer.unnormalize_actions(stacked).cpu().numpy().astype(np.float32)
        warm = warm if warm is not None else [None] * len(rows)
        probes = probes if probes is not None else [None] * len(rows)
        outputs = []
        for row, seed, actions, w, probe in zip(rows, seeds, robot, warm, probes, strict=True):
            if w is not None and w.inference_delay:
                actions[: w.inference_delay] = w.prev_actions[: w.inference_delay]
            if w is not None:
                cfg = self.warm_ood
                score = self.contrast(cfg, row, probe, warm=True)
                signals = ood_signals(self.warm_residuals(row, probe), cfg, score)
            else:
                cfg = self.cfg.ood
                score = self.contrast(cfg, row, None, warm=False)
                signals = ood_signals(row.residual_norms, cfg, score)
            outputs.append(
                PolicyOutput(
                    actions=actions,
                    nfe=row.nfe,
                    converged=row.converged,
                    ood_score=signals.score,
                    ood=is_ood(signals, cfg),
                    seed=seed,
                    residual_norms=row.residual_norms,
                    signals=signals,
                    warm_started=w is not None,
                    probe_nfe=probe.nfe if probe is not None else 0,
                    probe_residual_norms=probe.residual_norms if probe is not None else (),
                )
            )
        return outputs

    # --- the simple path -----------------------------------------------------------------

    @torch.inference_mode()
    def infer(self, requests: Sequence[InferenceRequest]) -> list[PolicyOutput]:
        """Plan for a batch of requests; rows keep their own K_max, τ, seed and warm start.

        A request with ``prev_actions`` is warm-started (``warm_start``); its cold probe row
        (``probe_row``) joins the same optimisation, so warm, cold and probe rows share every
        field evaluation."""
        prev: list[np.ndarray | None] = []
        for r in requests:
            if r.prev_actions is None and r.inference_delay:
                raise ObservationError("inference_delay", "needs prev_actions")
            checked = None
            if r.prev_actions is not None:
                checked = self.check_warm_start(r.prev_actions, r.inference_delay)
            prev.append(checked)
        cond = self.encode([r.observation for r in requests])
        resolved = [self.resolve(r) for r in requests]
        warm = [
            None if p is None else self.warm_start(p, r.inference_delay, seed)
            for p, r, (_, _, seed) in zip(prev, requests, resolved, strict=True)
        ]
        noise = [self.initial_noise(seed) for _, _, seed in resolved]
        x0 = torch.stack([w.x0 if w is not None else e for w, e in zip(warm, noise, strict=True)])
        if self.cfg.objective.kind == "rf":
            steps = [r.max_steps or self.default_max_steps for r in requests]
            return self.sample_rf(x0, cond, steps, [seed for *_, seed in resolved], warm)
        b = len(requests)
        opt = self.optimization()
        opt.join(
            range(b),
            x0,
            cond,
            [k for k, _, _ in resolved],
            [t for _, t, _ in resolved],
            [w.row if w is not None else None for w in warm],
        )
        probe_ids: dict[int, int] = {}  # probe row id → request index
        probe_x0, probe_k, probe_tau = [], [], []
        for i, w in enumerate(warm):
            settings = None if w is None else self.probe_row(resolved[i][0], resolved[i][1])
            if settings is not None:
                probe_ids[b + len(probe_ids)] = i
                probe_x0.append(noise[i])
                probe_k.append(settings[0])
                probe_tau.append(settings[1])
        if probe_ids:
            opt.join(list(probe_ids), torch.stack(probe_x0), cond[list(probe_ids.values())],
                     probe_k, probe_tau)  # fmt: skip
        rows: dict[int, RowResult] = {}
        while opt.active:
            rows.update((r.row_id, r) for r in opt.step())
        self.rows_evaluated += opt.rows_evaluated
        probes: list[RowResult | None] = [None] * b
        for pid, i in probe_ids.items():
            probes[i] = rows[pid]
        return self.finish_rows(
            [rows[i] for i in range(b)], [seed for *_, seed in resolved], warm, probes
        )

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
