"""Warm-started, real-time chunked inference on Meta-World: does GeCO pay for itself?

GeCO's field has no time input, so a robot that replans every 8 of 16 steps can start the
descent from the unexecuted tail of its last chunk (``prev_actions``) instead of noise, and
hold the d actions that execute while the call computes (``inference_delay``, real-time
chunking). This command measures it on the bundled checkpoint against rectified flow (RF)
retrained on the same demonstrations, backbone and budget:

1. **design** (tuning layouts, seeds from ``EVAL_SEED_BASE + 500000``, disjoint from the
   tables'): the warm start's initial iterate / schedule, how the overlap is held, RF's SDEdit
   start t₀, and the OOD design (a cold probe row and its budget, against the alternatives);
   each choice is made by a stated rule from its table;
2. **table** (Table 1 layouts, ``--episodes`` per MT10 task; OOD on 20 episodes per held-out
   task): success, mean NFE per call, boundary jump, per-call OOD AUROC for cold GeCO, warm
   GeCO, RF at 5/10/20 steps cold and RF warm;
3. **delay**: inference delay d ∈ {0, 1, 2, 4} control steps, success and boundary jump for
   naive switching, LeRobot's weighted averaging and GeCO's held prefix (and RF, naive);
4. **compute**: in-process milliseconds per call (batch 1, one thread) cold vs warm vs warm
   with its probe row.

Usage::

    python -m benchmarks.metaworld.warm --md benchmarks/metaworld/WARM.md

(about 25 minutes on 2 cores with the RF checkpoint in place; ``--rf DIR`` names it, default
``runs/warm-rf/checkpoints/rf``; without one, ``--train-rf`` recollects the full run's
demonstrations with the same seeds and trains it as ``run.py`` does, ~20–30 more minutes on one
core). The chosen design is ``results.json``'s ``design`` in ``--out``;
``python -m recipes.warm_defaults`` writes it into a checkpoint. ``--quick``: a
smoke test of every stage on a tiny RF model (~1 minute). ``--resume`` reuses evaluations
already in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import torch

from benchmarks.metaworld.warm_results import (
    CallTiming,
    Compute,
    Design,
    OodDesign,
    OodRow,
    RowSummary,
    WarmMeta,
    WarmResults,
    WarmTables,
    summarize,
)
from geco.checkpoint import load_config
from geco.config import OODConfig
from geco.ood import auroc, calibrate
from geco.sim.envs import EVAL_SEED_BASE, HELD_OUT, MT10, TaskEnv, observation
from geco.sim.evaluate import EvalPool, run_episodes
from geco.sim.planner import PlannerSpec
from geco.sim.rollout import Chunking, EpisodeResult, EvalSettings, episode_specs
from geco.training import STATE_DIR
from recipes.metaworld_profiles import FULL, QUICK
from recipes.warm_defaults import NEUTRAL, served_warm_start

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = ROOT / "models" / "geco-metaworld-mt10"
TUNE_SEED = 500_000  # design choices are made on layouts the tables do not report
DELAYS = (0, 1, 2, 4)


@dataclass(frozen=True)
class Sizes:
    tasks: tuple[str, ...]
    ood_tasks: tuple[str, ...]
    episodes: int  # per MT10 task, the tables
    ood_episodes: int  # per held-out task
    design_episodes: int  # per MT10 task, the design tables
    design_ood_episodes: int
    timing_calls: int
    workers: int = 2
    batch: int = 64
    episode_steps: int = 200


FULL_SIZES = Sizes(tuple(MT10), tuple(HELD_OUT), 50, 20, 20, 10, 200)
QUICK_SIZES = Sizes(
    ("reach-v3", "push-v3"), ("faucet-open-v3",), 2, 2, 2, 2, 10, 1, 16, episode_steps=40
)


# --- the warm-start designs measured ------------------------------------------------------------

NO_PROBE: dict[str, Any] = {"ood_score": "first_residual"}  # design rows: no probe row

#: Initial iterate and schedule (overlap free, no probe): name → sampler.warm_start changes.
ITERATE_DESIGNS: dict[str, dict[str, Any]] = {
    "repeat, η from η₁ (offset 0)": {"extension": "repeat", "offset": 0},
    "repeat, η from η₂ (offset 1)": {"extension": "repeat", "offset": 1},
    "repeat, η from η₃ (offset 2)": {"extension": "repeat", "offset": 2},
    "zero action, offset 1": {"extension": "zero", "offset": 1},
    "noise, offset 0": {"extension": "noise", "offset": 0},
    "repeat, constant η 0.08": {"extension": "repeat", "offset": 0, "step_sizes": [0.08]},
    "repeat, η 0.08 then secant": {
        "extension": "repeat",
        "offset": 0,
        "step_sizes": [0.08],
        "secant": [0.02, 0.25],
    },
    "repeat, η₁ then secant": {"extension": "repeat", "offset": 0, "secant": [0.02, 0.25]},
    "repeat, η₂ then secant": {"extension": "repeat", "offset": 1, "secant": [0.02, 0.25]},
}

#: How the n − d overlap actions after the held prefix are treated (on the chosen iterate).
OVERLAP_DESIGNS: dict[str, dict[str, Any]] = {
    "free (initial iterate only)": {"overlap": "free"},
    "soft, RTC weights × 5": {"overlap": "soft", "soft_weight": 5.0},
    "soft, RTC weights × 10": {"overlap": "soft", "soft_weight": 10.0},
    "soft, RTC weights × 15": {"overlap": "soft", "soft_weight": 15.0},
    "soft, RTC weights × 20": {"overlap": "soft", "soft_weight": 20.0},
    "hard (all n held)": {"overlap": "hard"},
}

#: (K_max, τ) a robot asks for on its warm calls; None: the checkpoint's default.
WARM_BUDGETS: tuple[tuple[int | None, float | None], ...] = (
    (None, None),
    (5, None),
    (4, None),
    (3, None),
    (2, None),
    (None, 3.0),
    (None, 4.0),
)
RF_START_TIMES = (0.2, 0.4, 0.6, 0.8)
PROBE_BUDGETS = (1, 2, 3, 4, 5, 10)
SLACK = 0.01  # a design may give up at most this much success on the tuning layouts


class Layouts(TypedDict, total=False):
    """Which episodes a row runs (``Bench.episodes``' keyword arguments)."""

    seed: int
    episodes: int
    ood_episodes: int
    trace: bool


def warm_start_json(changes: dict[str, Any]) -> str:
    """A ``sampler`` override: the whole warm-start sub-config, ``changes`` over NEUTRAL."""
    return json.dumps({"warm_start": {**NEUTRAL, **changes}}, sort_keys=True)


# --- running and summarising --------------------------------------------------------------------


@dataclass
class Bench:
    sizes: Sizes
    out: Path
    pool: EvalPool | None
    resume: bool
    geco: str
    rf: str
    base: str | None = None  # the GeCO field before warm-start fine-tuning, if compared
    summaries: dict[str, RowSummary] = field(default_factory=dict)

    def episodes(
        self,
        name: str,
        target: str,
        chunking: Chunking,
        sampler: str | None = None,
        max_steps: int | None = None,
        seed: int = 0,
        episodes: int | None = None,
        ood_episodes: int = 0,
        trace: bool = False,
    ) -> tuple[list[EpisodeResult], list[EpisodeResult]]:
        """MT10 episodes and held-out episodes of one configuration (cached by name)."""
        cached = self.out / "evals" / f"{name}.json"
        if self.resume and cached.is_file():
            payload = json.loads(cached.read_text())
            return (
                [EpisodeResult(**e) for e in payload["id"]],
                [EpisodeResult(**e) for e in payload["ood"]],
            )
        s = self.sizes
        n = episodes if episodes is not None else s.episodes
        specs = episode_specs(s.tasks, n, seed)
        ood_specs = episode_specs(s.ood_tasks, ood_episodes, seed) if ood_episodes else []
        settings = EvalSettings(
            tasks=s.tasks + s.ood_tasks,
            episodes=1,
            seed=seed,
            max_steps=max_steps,
            episode_steps=s.episode_steps,
            batch=s.batch,
            workers=s.workers,
            trace=trace,
            progress=False,
            chunking=chunking,
        )
        started = time.perf_counter()
        spec = PlannerSpec(target, sampler=sampler)
        results, _ = run_episodes(spec, specs + ood_specs, settings, name, pool=self.pool)
        ids, oods = results[: len(specs)], results[len(specs) :]
        cached.parent.mkdir(parents=True, exist_ok=True)
        cached.write_text(
            json.dumps({"id": [asdict(e) for e in ids], "ood": [asdict(e) for e in oods]}) + "\n"
        )
        print(f"{name}: {time.perf_counter() - started:.1f} s", flush=True)
        return ids, oods

    def row(self, name: str, *args: Any, **kwargs: Any) -> RowSummary:
        ids, oods = self.episodes(name, *args, **kwargs)
        summary = summarize(ids, oods)
        self.summaries[name] = summary
        print(f"  {name}: {_brief(summary)}", flush=True)
        return summary


def _brief(s: RowSummary) -> str:
    text = (
        f"success {s.success:.3f}, NFE {s.mean_nfe:.2f} ({s.mean_nfe_after_first:.2f} "
        f"after the first call), jump {s.jump:.3f}"
    )
    return text + (f", AUROC {s.auroc:.3f}" if s.auroc is not None else "")


def pick(rows: dict[str, RowSummary], reference: float, key: Callable[[RowSummary], float]) -> str:
    """The row with the smallest ``key`` among those within ``SLACK`` of ``reference``
    success (all rows if none is)."""
    fair = [k for k, s in rows.items() if s.success >= reference - SLACK - 1e-9] or list(rows)
    return min(fair, key=lambda k: (key(rows[k]), -rows[k].success))


def _nfe(s: RowSummary) -> float:
    return s.mean_nfe


def _jump(s: RowSummary) -> float:
    return s.jump


# --- stage 1: design ----------------------------------------------------------------------------


def design(b: Bench) -> Design:
    s = b.sizes
    tune: Layouts = {"seed": TUNE_SEED, "episodes": s.design_episodes}
    cold = b.row("design/cold", b.geco, Chunking(), **tune)
    warm = Chunking(mode="warm")
    iterate = {
        name: b.row(
            f"design/iterate {name}", b.geco, warm, warm_start_json({**c, **NO_PROBE}), **tune
        )
        for name, c in ITERATE_DESIGNS.items()
    }
    chosen_iterate = pick(iterate, cold.success, _nfe)
    base = ITERATE_DESIGNS[chosen_iterate]
    overlap = {
        name: b.row(
            f"design/overlap {name}",
            b.geco,
            warm,
            warm_start_json({**base, **c, **NO_PROBE}),
            **tune,
        )
        for name, c in OVERLAP_DESIGNS.items()
    }
    chosen_overlap = pick(overlap, cold.success, _jump)
    with_overlap = {**base, **OVERLAP_DESIGNS[chosen_overlap]}
    # Under delay: are the d executing actions frozen during the descent, or only copied into
    # the output? (With and without the chosen overlap pull.) Chosen by success at d = 4.
    dd = max(DELAYS)
    hold_rows = {"naive switching (reference)": b.row(
        f"design/hold naive d={dd}", b.geco, Chunking(delay=dd), **tune
    )}  # fmt: skip
    hold_designs: dict[str, dict[str, Any]] = {}
    for hold in ("frozen", "output"):
        hold_designs[f"{hold}, overlap free"] = {**base, "overlap": "free", "hold": hold}
        if with_overlap.get("overlap", "free") != "free":
            hold_designs[f"{hold}, overlap {chosen_overlap}"] = {**with_overlap, "hold": hold}
    for name, c in hold_designs.items():
        hold_rows[name] = b.row(
            f"design/hold {name} d={dd}",
            b.geco,
            Chunking(mode="warm", delay=dd),
            warm_start_json({**c, **NO_PROBE}),
            **tune,
        )
    chosen_hold = max(hold_designs, key=lambda k: (hold_rows[k].success, -hold_rows[k].jump))
    warm_start = hold_designs[chosen_hold]

    # What the robot asks for on its warm calls (max_steps / tolerance with prev_actions):
    # the served default (the checkpoint's K_max and τ) or a smaller budget / looser τ.
    cfg = load_config(b.geco).sampler
    budget_rows: dict[str, RowSummary] = {}
    budgets: dict[str, tuple[int | None, float | None]] = {}
    for k, tol in WARM_BUDGETS:
        name = f"K_max {k or cfg.max_steps}, τ {tol if tol is not None else cfg.tolerance:g}"
        name += " (served default)" if (k, tol) == (None, None) else ""
        budgets[name] = (k, tol)
        budget_rows[name] = b.row(
            f"design/budget {name}",
            b.geco,
            Chunking(mode="warm", warm_max_steps=k, warm_tolerance=tol),
            warm_start_json({**warm_start, **NO_PROBE}),
            **tune,
        )
    chosen_budget = pick(budget_rows, cold.success, _nfe)

    rf_cold = b.row("design/rf-5 cold", b.rf, Chunking(), max_steps=5, **tune)
    rf_rows = {
        f"t₀ = {t:g}": b.row(
            f"design/rf-5 t0={t:g}",
            b.rf,
            warm,
            warm_start_json({"rf_start_time": t}),
            max_steps=5,
            **tune,
        )
        for t in RF_START_TIMES
    }
    chosen_rf = pick(rf_rows, rf_cold.success, _nfe)
    rf_start_time = RF_START_TIMES[list(rf_rows).index(chosen_rf)]

    ood = ood_design(b, warm_start)
    return Design(
        cold=cold,
        iterate=iterate,
        chosen_iterate=chosen_iterate,
        overlap=overlap,
        chosen_overlap=chosen_overlap,
        hold=hold_rows,
        chosen_hold=chosen_hold,
        hold_delay=dd,
        budget=budget_rows,
        chosen_budget=chosen_budget,
        warm_budget=budgets[chosen_budget],
        rf_cold=rf_cold,
        rf=rf_rows,
        chosen_rf=chosen_rf,
        rf_start_time=rf_start_time,
        warm_start=warm_start,
        ood_rows=ood.rows,
        chosen_ood=ood.chosen,
        ood_score=ood.ood_score,
        probe_budget=ood.probe_budget,
        warm_ood=ood.warm_ood,
        design_probe_budget=ood.probe_budget,
    )


def ood_design(b: Bench, warm_start: dict[str, Any]) -> OodDesign:
    """Per-call AUROC (MT10 vs held-out) of each candidate OOD score on the same episodes:
    the cold call's (as served), the warm call's own final residual and its first one (at the
    warm iterate), and a cold probe row of P steps (r_{P−1}; P = 10 with τ is the cold call's
    trace exactly). The warm rollout runs a 10-step probe with τ = 0 once: a probe does not
    change the actions, so every shorter probe is a prefix of its trace."""
    s = b.sizes
    kw: Layouts = {
        "seed": TUNE_SEED,
        "episodes": s.design_episodes,
        "ood_episodes": s.design_ood_episodes,
        "trace": True,
    }
    cold_ids, cold_oods = b.episodes("design/ood cold", b.geco, Chunking(), **kw)
    probe = {"ood_score": "probe", "probe": {"max_steps": 10, "tolerance": 0.0}}
    sampler = warm_start_json({**warm_start, **probe})
    ids, oods = b.episodes("design/ood warm", b.geco, Chunking(mode="warm"), sampler, **kw)

    def warm_calls(eps: Sequence[EpisodeResult]) -> list[tuple[list[float], list[float]]]:
        out = []
        for e in eps:
            assert e.residuals is not None and e.probe_residuals is not None
            for j, (r, p) in enumerate(zip(e.residuals, e.probe_residuals, strict=True)):
                if j > 0 and p:  # warm calls only: the first call of an episode is cold
                    out.append((r, p))
        return out

    def cold_calls(eps: Sequence[EpisodeResult]) -> list[list[float]]:
        return [r for e in eps for j, r in enumerate(e.residuals or []) if j > 0]

    tau = load_config(b.geco).sampler.tolerance
    wi, wo = warm_calls(ids), warm_calls(oods)
    rows: dict[str, OodRow] = {}

    def add(
        name: str,
        ids_: Sequence[float],
        oods_: Sequence[float],
        cost: float,
        serve: tuple[str, int | None] | None = None,
    ) -> None:
        rows[name] = OodRow(auroc(ids_, oods_), cost, serve)

    ci, co = cold_calls(cold_ids), cold_calls(cold_oods)
    add("cold call (as served)", [r[-1] for r in ci], [r[-1] for r in co], 0.0)
    add("warm call, final residual", [r[-1] for r, _ in wi], [r[-1] for r, _ in wo], 0.0,
        ("final_residual", None))  # fmt: skip
    add("warm call, first residual (at the warm iterate)", [r[0] for r, _ in wi],
        [r[0] for r, _ in wo], 0.0, ("first_residual", None))  # fmt: skip
    for p in PROBE_BUDGETS:
        add(f"probe row, {p} steps (τ = 0)", [q[p - 1] for _, q in wi], [q[p - 1] for _, q in wo],
            float(p), ("probe", p))  # fmt: skip
        early_i, early_o = [_early(q[:p], tau) for _, q in wi], [_early(q[:p], tau) for _, q in wo]
        nfe = float(np.mean([len(_cut(q[:p], tau)) for _, q in wi]))
        add(f"probe row, ≤ {p} steps (τ = {tau:g})", early_i, early_o, nfe)
    reference = rows["cold call (as served)"].auroc
    servable = {k: r.serve for k, r in rows.items() if r.serve is not None}
    fair = [k for k in servable if rows[k].auroc >= reference - 0.02 + 1e-9]
    chosen = min(fair or servable, key=lambda k: (rows[k].extra_nfe, -rows[k].auroc))
    kind, budget = servable[chosen]
    probes = [p for p in PROBE_BUDGETS if f"probe row, {p} steps (τ = 0)" in fair]
    probe_budget = min(probes) if probes else max(PROBE_BUDGETS)
    if kind == "probe" and budget is not None:  # a probe row's serve always names its steps
        probe_budget = budget
    # Thresholds for warm calls' score: calibrated on the warm rollout's MT10 calls of the first
    # half of its layouts, as geco.ood.calibrate does for cold calls (the 0.9 quantile).
    half = EVAL_SEED_BASE + TUNE_SEED + max(s.design_episodes // 2, 1)
    calibration = []
    for e in ids:
        if e.seed < half:
            for r, q in list(zip(e.residuals or [], e.probe_residuals or [], strict=True))[1:]:
                trace = {"probe": q[: budget or 10], "first_residual": r[:1]}.get(kind, r)
                calibration.append(trace)
    cfg = load_config(b.geco)
    warm_ood: OODConfig = calibrate(calibration, cfg.ood, 0.9)
    provenance = {
        "quantile": 0.9,
        "data": f"meta-world warm rollouts ({kind}): " + ",".join(s.tasks),
        "episodes_per_task": max(s.design_episodes // 2, 1),
        "max_steps": budget or 0,
        "seed": TUNE_SEED,
    }
    warm_ood = warm_ood.model_copy(update={"calibration": provenance})
    return OodDesign(rows, chosen, kind, probe_budget, warm_ood)


def _cut(trace: Sequence[float], tau: float) -> Sequence[float]:
    for k, r in enumerate(trace):
        if r < tau:
            return trace[: k + 1]
    return trace


def _early(trace: Sequence[float], tau: float) -> float:
    return float(_cut(trace, tau)[-1])


# --- stages 2 and 3: the tables -----------------------------------------------------------------


def tables(b: Bench, d: Design) -> WarmTables:
    s = b.sizes
    served = warm_start_json(served_warm_start(d.to_json()))
    rf_warm = warm_start_json({"rf_start_time": d.rf_start_time})
    kw: Layouts = {"ood_episodes": s.ood_episodes}
    main = {
        "GeCO cold": b.row("table/geco cold", b.geco, Chunking(), **kw),
        "GeCO warm": b.row(
            f"table/geco warm ood={d.ood_score}", b.geco, Chunking(mode="warm"), served, **kw
        ),
    }
    if d.ood_score not in ("probe", "contrast"):  # the probe design, end to end
        probe = warm_start_json(served_warm_start(d.to_json(), probe=True))
        main[f"GeCO warm, OOD from a {d.probe_budget}-step probe row"] = b.row(
            "table/geco warm probe", b.geco, Chunking(mode="warm"), probe, **kw
        )
    # The chosen warm-call budget is part of the served defaults (served_warm_start).
    if b.base is not None:  # the same settings on the field before warm-start fine-tuning
        main["GeCO cold, field not trained on warm iterates"] = b.row(
            "table/base cold", b.base, Chunking(), **kw
        )
        main["GeCO warm, field not trained on warm iterates"] = b.row(
            f"table/base warm ood={d.ood_score}", b.base, Chunking(mode="warm"), served, **kw
        )
    if d.chosen_overlap != "soft, RTC weights × 10":
        soft = {**served_warm_start(d.to_json()), "overlap": "soft", "soft_weight": 10.0}
        main["GeCO warm, soft overlap × 10 (not chosen)"] = b.row(
            f"table/geco warm soft10 ood={d.ood_score}",
            b.geco,
            Chunking(mode="warm"),
            warm_start_json(soft),
            **kw,
        )
    for n in (5, 10, 20):
        main[f"RF {n} steps, cold"] = b.row(
            f"table/rf-{n} cold", b.rf, Chunking(), max_steps=n, **kw
        )
    main[f"RF 5 steps, warm (SDEdit t₀ = {d.rf_start_time:g})"] = b.row(
        "table/rf-5 warm", b.rf, Chunking(mode="warm"), rf_warm, max_steps=5, **kw
    )
    main[f"RF 10 steps, warm (SDEdit t₀ = {d.rf_start_time:g})"] = b.row(
        "table/rf-10 warm", b.rf, Chunking(mode="warm"), rf_warm, max_steps=10, **kw
    )
    delay: dict[int, dict[str, RowSummary]] = {}
    for dd in DELAYS:
        delay[dd] = {
            "GeCO, naive switching": main["GeCO cold"]
            if dd == 0
            else b.row(f"delay/geco naive d={dd}", b.geco, Chunking(delay=dd)),
            "GeCO, weighted average (0.3·old + 0.7·new)": b.row(
                f"delay/geco average d={dd}", b.geco, Chunking(mode="average", delay=dd)
            ),
            "GeCO, held prefix (warm, inference_delay = d)": main["GeCO warm"]
            if dd == 0
            else b.row(f"delay/geco held d={dd}", b.geco, Chunking(mode="warm", delay=dd), served),
            "RF 5 steps, naive switching": main["RF 5 steps, cold"]
            if dd == 0
            else b.row(f"delay/rf-5 naive d={dd}", b.rf, Chunking(delay=dd), max_steps=5),
        }
    return WarmTables(main, delay)


# --- stage 4: compute per call ------------------------------------------------------------------


def compute(b: Bench, d: Design) -> Compute:
    """In-process ms per call at batch 1 on one thread: cold, warm, warm + probe row, on the
    (observation, prev_actions) pairs of a short warm rollout per task."""
    from geco.config import replace as replace_config
    from geco.policy import GeCOPolicy, PolicyRequest

    torch.set_num_threads(1)
    policy = GeCOPolicy.from_checkpoint(b.geco)
    design = d.to_json()
    policy.cfg = replace_config(policy.cfg, sampler={"warm_start": served_warm_start(design)})
    probed = GeCOPolicy(
        replace_config(policy.cfg, sampler={"warm_start": served_warm_start(design, probe=True)}),
        policy.model,
    )
    pairs: list[tuple[dict[str, Any], np.ndarray, int]] = []
    per_task = max(b.sizes.timing_calls // len(b.sizes.tasks), 1)
    for t, task in enumerate(b.sizes.tasks):
        env = TaskEnv(task)
        state = env.reset(TUNE_SEED + 2_000_000 + t)
        prev = None
        for j in range(per_task):
            obs = observation(state, task)
            (out,) = policy.infer([PolicyRequest(obs, seed=j, prev_actions=prev)])
            if prev is not None:
                pairs.append((obs, prev, j))
            for action in out.actions[:8]:
                state, _ = env.step(action)
            prev = out.actions[8:].copy()
    modes: dict[str, Callable[[dict[str, Any], np.ndarray, int], Any]] = {
        "cold": lambda o, p, j: policy.infer([PolicyRequest(o, seed=j)])[0],
        f"warm (served: OOD {d.ood_score})": lambda o, p, j: policy.infer(
            [PolicyRequest(o, seed=j, prev_actions=p)]
        )[0],
        f"warm + {d.probe_budget}-step probe row": lambda o, p, j: probed.infer(
            [PolicyRequest(o, seed=j, prev_actions=p)]
        )[0],
    }
    for call in modes.values():  # warm-up
        for o, p, j in pairs[:5]:
            call(o, p, j)
    # The modes take turns call by call (three rounds), so the shared machine's load
    # fluctuations fall on all of them alike.
    ms: dict[str, list[float]] = {name: [] for name in modes}
    nfe: dict[str, list[int]] = {name: [] for name in modes}
    rows: dict[str, list[int]] = {name: [] for name in modes}
    for _ in range(3):
        for o, p, j in pairs:
            for name, call in modes.items():
                t0 = time.perf_counter()
                out = call(o, p, j)
                ms[name].append(1e3 * (time.perf_counter() - t0))
                nfe[name].append(out.nfe)
                rows[name].append(out.nfe + out.probe_nfe)
    timings: dict[str, CallTiming] = {}
    for name in modes:
        timings[name] = CallTiming(
            calls=len(ms[name]),
            mean_ms=float(np.mean(ms[name])),
            p50_ms=float(np.percentile(ms[name], 50)),
            p99_ms=float(np.percentile(ms[name], 99)),
            mean_nfe=float(np.mean(nfe[name])),
            rows_evaluated=float(np.mean(rows[name])),
        )
        print(f"compute {name}: {asdict(timings[name])}", flush=True)
    field_ms: dict[int, float] = {}
    # What one more row costs: a field evaluation of a batch of 2 vs 1 (the probe's price).
    with torch.inference_mode():
        cond = policy.encode([pairs[0][0]])
        x = torch.zeros(1, policy.cfg.action.horizon, policy.cfg.action.dim)
        for rows_ in (1, 2):
            xs, cs = x.expand(rows_, -1, -1).contiguous(), cond.expand(rows_, -1, -1).contiguous()
            for _ in range(20):
                policy.model.geco_field(xs, cs)
            t0 = time.perf_counter()
            for _ in range(200):
                policy.model.geco_field(xs, cs)
            field_ms[rows_] = 1e3 * (time.perf_counter() - t0) / 200
    return Compute(timings, field_ms_batch1=field_ms[1], field_ms_batch2=field_ms[2])


# --- the page -----------------------------------------------------------------------------------


def _f(v: float, digits: int = 3) -> str:
    return "–" if v != v else f"{v:.{digits}f}"


def page(d: Design, t: WarmTables, c: Compute, meta: WarmMeta) -> str:
    lines = [
        "# Warm-started, real-time chunked inference (Meta-World MT10)",
        "",
        f"Command: `{meta.command}` — {meta.seconds:.0f} s, {meta.machine}. "
        "From scratch: `python -m benchmarks.metaworld.warm --md benchmarks/metaworld/WARM.md` "
        "(add `--train-rf` without an RF checkpoint; `--resume` reuses the evaluations in "
        "`--out`), then `python -m recipes.warm_defaults runs/metaworld-warm/results.json "
        "models/geco-metaworld-mt10` writes the chosen defaults.",
        f"GeCO: `{meta.geco}`{meta.geco_note}; RF: `{meta.rf}` "
        "(retrained on the same demonstrations, backbone and budget; normalisation statistics "
        f"{'identical to' if meta.same_stats else 'DIFFERENT from'} the bundled model's).",
        "",
        f"Served defaults: K_max {meta.k_max}, τ {meta.tau:g}. "
        "Definitions. *NFE per call*: field evaluations of the call's action row, averaged over "
        "every call (an episode's first call is always cold); *after first*: over the warm "
        "calls only. The probe row's evaluations are not in NFE: they run beside the warm row "
        "in the same batch (its own column; *sequential* = max(action, probe) per call, the "
        "steps a call waits for). *Boundary jump*: at each hand-over ‖a_first_new − "
        "a_last_executed‖₂ in robot units (the first action executed from the new reply vs "
        "the one executed just before it), averaged over hand-overs; *within-chunk*: the same "
        "norm between consecutive actions of one chunk, the smoothness a hand-over is compared "
        "with. *OOD AUROC*: per call, the served `ood_score` of every call of the MT10 episodes "
        "vs every call of the held-out episodes (button-press, faucet-open, handle-pull, "
        "dial-turn, hammer). Success: mean of the per-task rates.",
        "",
    ]
    lines += _targets_page(t)
    lines += _design_page(d)
    lines += _table_page(t)
    lines += _compute_page(c)
    return "\n".join(lines) + "\n"


def _row(name: str, s: RowSummary, ood: bool = True) -> str:
    cells = [
        _f(s.success),
        _f(s.mean_nfe, 2),
        _f(s.mean_nfe_after_first, 2),
        _f(s.probe_nfe, 2),
        _f(s.jump),
        _f(s.inner),
    ]
    if ood:
        cells.append(_f(_auroc(s)))
    return f"| {name} | " + " | ".join(cells) + " |"


HEAD = (
    "| | success | NFE / call | NFE after first | probe NFE | boundary jump | within-chunk "
    "| OOD AUROC |\n|---|---:|---:|---:|---:|---:|---:|---:|"
)


def _auroc(s: RowSummary) -> float:
    return float("nan") if s.auroc is None else s.auroc


def _targets_page(t: WarmTables) -> list[str]:
    main, delay = t.main, t.delay
    cold, warm = main["GeCO cold"], main["GeCO warm"]

    def met(ok: bool) -> str:
        return "**met**" if ok else "**not met**"

    def nfe_line(name: str, s: RowSummary) -> str:
        ok = s.mean_nfe <= 3.0 and s.success >= cold.success - 0.005 - 1e-9
        return (
            f"- NFE ≤ 3.0 per call at success ≥ cold − 0.005 ({name}): {met(ok)} — "
            f"{s.mean_nfe:.2f} per call ({s.mean_nfe_after_first:.2f} on warm calls), "
            f"success {s.success:.3f} vs cold {cold.success:.3f}"
        )

    lines = ["## Targets", "", nfe_line("served defaults, the chosen warm-call budget", warm)]
    drop = 1.0 - warm.jump / cold.jump
    lines.append(
        f"- boundary jump down ≥ 30 %: {met(drop >= 0.3)} — {warm.jump:.3f} vs cold "
        f"{cold.jump:.3f} ({100 * drop:.0f} % lower)"
    )
    lines.append(
        f"- per-call OOD AUROC warm ≥ cold − 0.02: {met(_auroc(warm) >= _auroc(cold) - 0.02)}"
        f" — {_auroc(warm):.3f} vs {_auroc(cold):.3f}"
    )
    d4, d0 = delay[max(DELAYS)], delay[0]
    held = "GeCO, held prefix (warm, inference_delay = d)"
    naive, avg = "GeCO, naive switching", "GeCO, weighted average (0.3·old + 0.7·new)"
    loss = d0[held].success - d4[held].success
    beats = d4[held].success > max(d4[naive].success, d4[avg].success)
    lines.append(
        f"- at d = {max(DELAYS)} the held prefix loses ≤ 1 point vs d = 0 and beats naive "
        f"switching and weighted averaging: {met(loss <= 0.01 + 1e-9 and beats)} — "
        f"{d4[held].success:.3f} vs {d0[held].success:.3f} at d = 0 "
        f"({100 * loss:.1f} points); naive {d4[naive].success:.3f}, weighted average "
        f"{d4[avg].success:.3f}"
    )
    lines += [
        "",
        'What was tried for each and what would close the misses: `README.md` ("Warm starts '
        'and real-time chunking").',
    ]
    return [*lines, ""]


def _design_page(d: Design) -> list[str]:
    head = "| design | success | NFE / call | NFE after first | probe NFE | boundary jump | "
    head += "within-chunk |\n|---|---:|---:|---:|---:|---:|---:|"
    out = [
        "## 1. Design (tuning layouts: seeds from EVAL_SEED_BASE + 500000, "
        f"{d.cold.episodes // max(len(d.cold.per_task), 1)} episodes per task)",
        "",
        f"Rule: among designs within {SLACK} of cold GeCO's success on these layouts, the "
        "lowest mean NFE (initial iterate), the lowest boundary jump (overlap), the lowest "
        "NFE (RF's t₀, the warm-call budget); the hold under delay: the highest success; the "
        "OOD design: the cheapest servable score whose per-call AUROC is within 0.02 of the "
        "cold call's.",
        "",
        "### Initial iterate and schedule (overlap free, no probe)",
        "",
        head,
        _row("cold GeCO (reference)", d.cold, ood=False),
    ]
    out += [
        _row(("**" + k + "** ←" if k == d.chosen_iterate else k), s, ood=False)
        for k, s in d.iterate.items()
    ]
    out += ["", "### Overlap after the held prefix (on the chosen iterate)", "", head]
    out += [
        _row(("**" + k + "** ←" if k == d.chosen_overlap else k), s, ood=False)
        for k, s in d.overlap.items()
    ]
    out += [
        "",
        f"### The held prefix under inference delay d = {d.hold_delay}: frozen during the "
        "descent, or copied into the output only (rule: the highest success)",
        "",
        head,
    ]
    out += [
        _row(("**" + k + "** ←" if k == d.chosen_hold else k), s, ood=False)
        for k, s in d.hold.items()
    ]
    out += [
        "",
        "### What the robot asks for on its warm calls (`max_steps` / `tolerance` with "
        "`prev_actions`; rule: the lowest NFE within the slack)",
        "",
        head,
    ]
    out += [
        _row(("**" + k + "** ←" if k == d.chosen_budget else k), s, ood=False)
        for k, s in d.budget.items()
    ]
    out += ["", "### Rectified flow warm-started (SDEdit, 5 Euler steps)", "", head]
    out.append(_row("RF 5 steps cold (reference)", d.rf_cold, ood=False))
    out += [
        _row(("**" + k + "** ←" if k == d.chosen_rf else k), s, ood=False) for k, s in d.rf.items()
    ]
    out += [
        "",
        "### OOD score of a warm call (same episodes: warm rollouts with a 10-step τ = 0 probe, "
        "cold rollouts for the cold row; warm calls only)",
        "",
        "| score | per-call AUROC | extra evaluations per call |",
        "|---|---:|---:|",
    ]
    for k, r in d.ood_rows.items():
        out.append(f"| {k} | {r.auroc:.3f} | {r.extra_nfe:.2f} |")
    out += [
        "",
        f"Chosen: **{d.chosen_ood}** (the cheapest servable score within 0.02 of the cold "
        f"call's AUROC; the smallest probe that qualifies has {d.design_probe_budget} "
        "steps). An AUROC below 0.5 means the score is *lower* on the held-out tasks.",
        "",
    ]
    if d.contrast_served:
        out += [
            "Served instead, and in every table below: the contrast score "
            f"(`ood_score: contrast`, a {d.probe_budget}-step probe row), which "
            "`benchmarks/metaworld/ood.py --apply` calibrated into the checkpoint "
            "(`benchmarks/metaworld/OOD.md`); this table does not measure it.",
            "",
        ]
    return out


def served_ood(d: Design, checkpoint: Path) -> Design:
    """``d`` with the checkpoint's OOD design for warm calls where ``ood.py`` calibrated the
    contrast score into it (``ood.py``'s calibration supersedes this page's OOD choice)."""
    ws = load_config(checkpoint).sampler.warm_start
    if ws.ood_score != "contrast" or ws.ood is None or ws.probe.max_steps is None:
        return d
    return replace(
        d,
        contrast_served=True,
        ood_score="contrast",
        warm_ood=ws.ood,
        probe_budget=ws.probe.max_steps,
    )


def _table_page(t: WarmTables) -> list[str]:
    out = [
        "## 2. Cold vs warm (Table 1 layouts; OOD on the held-out tasks' layouts)",
        "",
        HEAD,
        *[_row(k, s) for k, s in t.main.items()],
        "",
        "## 3. Inference delay d (the robot executes d more actions of its chunk while a call "
        "computes)",
        "",
        "| d | method | success | NFE / call | boundary jump | within-chunk |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for dd, rows in t.delay.items():
        for k, s in rows.items():
            out.append(
                f"| {dd} | {k} | {_f(s.success)} | {_f(s.mean_nfe, 2)} | "
                f"{_f(s.jump)} | {_f(s.inner)} |"
            )
    out.append("")
    return out


def _compute_page(c: Compute) -> list[str]:
    out = [
        "## 4. Compute per call (in-process, batch 1, one torch thread)",
        "",
        "| mode | calls | mean ms | p50 ms | p99 ms | NFE (action row) | rows evaluated |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for k, r in c.modes.items():
        out.append(
            f"| {k} | {r.calls} | {r.mean_ms:.2f} | {r.p50_ms:.2f} | "
            f"{r.p99_ms:.2f} | {r.mean_nfe:.2f} | {r.rows_evaluated:.2f} |"
        )
    out += [
        "",
        f"One field evaluation: {c.field_ms_batch1:.3f} ms for 1 row, "
        f"{c.field_ms_batch2:.3f} ms for 2 (the probe row's marginal price).",
        "",
    ]
    return out


# --- the RF checkpoint --------------------------------------------------------------------------


def rf_unfinished(path: Path) -> str | None:
    """Why ``path`` is not a finished checkpoint, or None when it is one.

    A training run stopped between saves leaves a ``config.json`` beside its last save; its
    ``train_state`` says how far it got, and ``--train-rf`` resumes it from there."""
    if not (path / "config.json").is_file():
        return "no RF checkpoint"
    state = path / STATE_DIR / "state.json"
    if state.is_file():
        saved = json.loads(state.read_text())
        if saved["step"] < saved["train"]["steps"]:
            return f"an unfinished training run (step {saved['step']} of {saved['train']['steps']})"
    return None


def ensure_rf(path: Path, quick: bool, train: bool, command: str) -> Path:
    why = rf_unfinished(path)
    if why is None:
        return path
    if not train:
        raise SystemExit(f"{path}: {why}; pass --train-rf (or --rf DIR)")
    from geco.sim.collect import collect
    from recipes.lanes import train_all

    out = path.parent.parent  # <out>/checkpoints/rf
    profile = FULL
    if quick:
        profile = replace(QUICK, tasks=QUICK_SIZES.tasks, demos=4, train_steps=200, workers=1)
    data = out / "data" / "train"
    if not (data / "dataset.json").is_file():
        collect(profile.tasks, profile.demos, data, seed=0, workers=profile.workers)
    train_all(profile, data, out, command, only={"rf"})
    return path


def ensure_quick_geco(out: Path, command: str) -> Path:
    """--quick: a tiny GeCO field on the quick RF's data (the bundled one is for real runs)."""
    path = out / "checkpoints" / "geco"
    if (path / "config.json").is_file():
        return path
    from recipes.lanes import train_all

    profile = replace(
        QUICK, tasks=QUICK_SIZES.tasks, demos=4, train_steps=200, workers=1, alphas=(0.8,)
    )
    train_all(profile, out / "data" / "train", out, command, only={"geco"})
    return path


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="smoke test (~1 min)")
    parser.add_argument("--out", default=None, help="default runs/metaworld-warm[-quick]")
    parser.add_argument("--rf", default=None, help="RF checkpoint (default: see the docstring)")
    parser.add_argument("--geco", default=None, help="GeCO checkpoint (default: the bundled one)")
    parser.add_argument("--train-rf", action="store_true", help="train the RF model if missing")
    parser.add_argument("--md", default=None, help="also write the results page here")
    parser.add_argument(
        "--base",
        default=None,
        help="also run the served settings on this GeCO checkpoint (e.g. the field before "
        "warm-start fine-tuning)",
    )
    parser.add_argument("--resume", action="store_true", help="reuse evaluations in --out")
    parser.add_argument("--episodes", type=int, default=None, help="per MT10 task (tables)")
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    sizes = QUICK_SIZES if args.quick else FULL_SIZES
    if args.episodes:
        sizes = replace(sizes, episodes=args.episodes)
    if args.workers:
        sizes = replace(sizes, workers=args.workers)
    out = Path(args.out or ("runs/metaworld-warm-quick" if args.quick else "runs/metaworld-warm"))
    out.mkdir(parents=True, exist_ok=True)
    command = "python -m benchmarks.metaworld.warm " + shlex.join(sys.argv[1:])
    started = time.perf_counter()
    if args.quick:
        rf = ensure_rf(Path(args.rf or out / "checkpoints" / "rf"), True, True, command)
        geco = ensure_quick_geco(out, command)
    else:
        rf = ensure_rf(
            Path(args.rf or "runs/warm-rf/checkpoints/rf"), False, args.train_rf, command
        )
        geco = Path(args.geco).resolve() if args.geco else BUNDLED
    same = load_config(rf).normalization == load_config(geco).normalization
    pool = EvalPool(sizes.workers) if sizes.workers > 1 else None
    try:
        b = Bench(sizes, out, pool, args.resume, str(geco), str(rf), args.base)
        d = served_ood(design(b), geco)
        t = tables(b, d)
    finally:
        if pool is not None:
            pool.close()
    c = compute(b, d)
    meta = WarmMeta(
        command=command,
        seconds=time.perf_counter() - started,
        machine=f"{platform.machine()}, 1 torch thread per process, {sizes.workers} "
        f"evaluation processes, torch {torch.__version__}",
        geco=str(geco.relative_to(ROOT)) if geco.is_relative_to(ROOT) else str(geco),
        rf=str(rf),
        geco_note=" (the bundled checkpoint's weights)" if geco == BUNDLED else "",
        same_stats=same,
        k_max=load_config(geco).sampler.max_steps,
        tau=load_config(geco).sampler.tolerance,
    )
    text = page(d, t, c, meta)
    (out / "WARM.md").write_text(text)
    results = WarmResults(d, t, c, meta)
    (out / "results.json").write_text(json.dumps(results.to_json(), indent=1, default=str) + "\n")
    if args.md:
        Path(args.md).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
