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
from geco.config import GeCOConfig
from geco.model import GeCOModel
from geco.networks.graphs import GraphedField
from geco.normalization import Normalizer
from geco.observation import ObservationPreparer
from geco.ood import OODSignals, is_ood, ood_signals
from geco.sampler import GeCOOptimization, RowResult, fm_loss_proxy, rf_euler_sample

MAX_SEED = 2**63 - 1


@dataclass(frozen=True)
class InferenceRequest:
    """One planning call. ``None`` parameters take the checkpoint's sampler defaults."""

    observation: Mapping[str, Any]
    max_steps: int | None = None
    tolerance: float | None = None
    seed: int | None = None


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
        self.preparer = ObservationPreparer(cfg.observation, self.normalizer)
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

    def resolve(self, request: InferenceRequest) -> tuple[int, float, int]:
        """(K_max, τ, seed) of a request, defaults filled in."""
        max_steps = (
            request.max_steps if request.max_steps is not None else self.cfg.sampler.max_steps
        )
        tolerance = (
            request.tolerance if request.tolerance is not None else self.cfg.sampler.tolerance
        )
        seed = request.seed if request.seed is not None else secrets.randbelow(MAX_SEED)
        return max_steps, tolerance, seed

    def finish(self, row: RowResult, seed: int) -> PolicyOutput:
        return self.finish_rows([row], [seed])[0]

    def finish_rows(self, rows: Sequence[RowResult], seeds: Sequence[int]) -> list[PolicyOutput]:
        """Outputs of finished rows: one unnormalisation and one host copy for all of them
        (a server's worker finishes several rows per step; each torch op is a GIL hand-off)."""
        if not rows:
            return []
        stacked = torch.stack([row.actions for row in rows]).float()
        robot = self.normalizer.unnormalize_actions(stacked).cpu().numpy().astype(np.float32)
        outputs = []
        for row, seed, actions in zip(rows, seeds, robot, strict=True):
            signals = ood_signals(row.residual_norms, self.cfg.ood)
            outputs.append(
                PolicyOutput(
                    actions=actions,
                    nfe=row.nfe,
                    converged=row.converged,
                    ood_score=signals.score,
                    ood=is_ood(signals, self.cfg.ood),
                    seed=seed,
                    residual_norms=row.residual_norms,
                    signals=signals,
                )
            )
        return outputs

    # --- the simple path -----------------------------------------------------------------

    @torch.inference_mode()
    def infer(self, requests: Sequence[InferenceRequest]) -> list[PolicyOutput]:
        """Plan for a batch of requests; rows keep their own K_max, τ and seed."""
        cond = self.encode([r.observation for r in requests])
        resolved = [self.resolve(r) for r in requests]
        x0 = torch.stack([self.initial_noise(seed) for _, _, seed in resolved])
        if self.cfg.objective.kind == "rf":
            steps = [r.max_steps or self.default_max_steps for r in requests]
            return self.sample_rf(x0, cond, steps, [seed for *_, seed in resolved])
        opt = self.optimization()
        opt.join(
            range(len(requests)), x0, cond, [k for k, _, _ in resolved], [t for _, t, _ in resolved]
        )
        rows: list[RowResult] = []
        while opt.active:
            rows += opt.step()
        self.rows_evaluated += opt.rows_evaluated
        rows.sort(key=lambda r: r.row_id)
        return self.finish_rows(rows, [resolved[row.row_id][2] for row in rows])

    @torch.inference_mode()
    def sample_rf(
        self, x0: Tensor, cond: Tensor, steps: Sequence[int], seeds: Sequence[int]
    ) -> list[PolicyOutput]:
        """Rectified-flow baseline for prepared rows: Euler over each row's fixed step count.

        Every row of one Euler pass takes the same N, so rows asking for different counts are
        sampled in groups. The OOD score is the flow-matching-loss proxy (one more evaluation).
        """
        outputs: dict[int, PolicyOutput] = {}
        for n in sorted(set(steps)):
            index = [i for i, s in enumerate(steps) if s == n]
            sel = torch.tensor(index, device=self.device)
            actions = rf_euler_sample(self.model.rf_field, x0[sel], cond[sel], n)
            self.rows_evaluated += n * len(index)
            proxy_noise = torch.stack([self.initial_noise(seeds[i] ^ 0x5EED) for i in index])
            proxy = fm_loss_proxy(
                self.model.rf_field, actions, cond[sel], proxy_noise, self.cfg.sampler.rf_proxy_time
            ).tolist()
            robot = self.normalizer.unnormalize_actions(actions).cpu().numpy().astype(np.float32)
            threshold = self.cfg.ood.score_threshold
            for j, i in enumerate(index):
                outputs[i] = PolicyOutput(
                    actions=robot[j],
                    nfe=n,
                    converged=False,
                    ood_score=float(proxy[j]),
                    ood=threshold is not None and proxy[j] > threshold,
                    seed=seeds[i],
                )
        return [outputs[i] for i in range(len(steps))]
