"""Warm starts and real-time chunking: the sampler's warm rows (initial iterate, schedule offset,
frozen prefix, soft prior) on analytic fields, and ``GeCOPolicy``'s contract around them —
``check_warm_start`` refusals, the held prefix copied bit for bit, the cold probe row, cold
calls unchanged, warm and cold rows batched together."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geco.config import PAPER_STEP_SIZES, replace
from geco.errors import ObservationError
from geco.policy import GeCOPolicy, PolicyRequest, soft_mask
from geco.sampler import GeCOOptimization, WarmRow, geco_optimize
from geco.toy import STATE_KEY, label_state


class LinearField:
    """f(x, s) = c·(x − s): the zero is the condition itself; counts rows and calls."""

    def __init__(self, gain: float = 8.0) -> None:
        self.gain = gain
        self.rows = 0

    def __call__(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        self.rows += x.shape[0]
        return self.gain * (x - cond)


def _rows(n: int, horizon: int = 6, dim: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, horizon, dim, generator=g), torch.randn(n, horizon, dim, generator=g)


# --- the sampler -------------------------------------------------------------------------------


def test_frozen_prefix_is_held_bitwise_and_left_out_of_the_norm():
    x0, cond = _rows(1)
    (row,), _ = geco_optimize(LinearField(), x0, cond, [0.1], [30], [1e-3], [WarmRow(frozen=2)])
    assert torch.equal(row.actions[:2], x0[0, :2])
    # The free part converged to the zero; the held part is far from it and does not count.
    assert torch.allclose(row.actions[2:], cond[0, 2:], atol=1e-3)
    assert row.converged and row.score < 1e-3
    assert (x0[0, :2] - cond[0, :2]).norm() > 0.1


def test_warm_start_from_a_converged_chunk_converges_within_two_evaluations():
    x0, cond = _rows(3)
    cold, _ = geco_optimize(LinearField(), x0, cond, PAPER_STEP_SIZES, [30] * 3, [0.4] * 3)
    assert all(r.converged for r in cold) and min(r.nfe for r in cold) > 2
    start = torch.stack([r.actions for r in cold])
    for warm in (WarmRow(offset=1), WarmRow(offset=1, frozen=2)):
        rows, _ = geco_optimize(
            LinearField(), start, cond, PAPER_STEP_SIZES, [30] * 3, [0.4] * 3, [warm] * 3
        )
        assert all(r.converged and r.nfe <= 2 for r in rows)


def test_schedule_offset_and_own_step_sizes():
    field = LinearField(gain=1.0)
    opt = GeCOOptimization(field, [0.5, 0.25, 0.125])
    x = torch.ones(3, 1, 1)
    rows = [None, WarmRow(offset=1), WarmRow(step_sizes=(0.75,))]
    opt.join([0, 1, 2], x, torch.zeros(3, 1, 1), [1, 1, 1], [0.0] * 3, rows)
    out = {r.row_id: r.actions.item() for r in opt.step()}
    assert out == {0: 0.5, 1: 0.75, 2: 0.25}


def test_soft_prior_pulls_towards_it_and_only_where_weighted():
    x0, cond = _rows(1, horizon=4)
    prior = torch.zeros(4, 2)
    weights = torch.tensor([0.0, 8.0, 0.0, 0.0])  # as strong as the field, on action 1 only
    warm = WarmRow(prior=prior, weights=weights)
    (row,), _ = geco_optimize(LinearField(), x0, cond, [0.05], [200], [1e-4], [warm])
    # f + w (a − p) = 8 (a − s) + 8 a = 0  →  a = s / 2 where weighted; a = s elsewhere.
    assert torch.allclose(row.actions[1], cond[0, 1] / 2, atol=1e-4)
    assert torch.allclose(row.actions[[0, 2, 3]], cond[0, [0, 2, 3]], atol=1e-4)


def test_warm_and_cold_rows_in_one_batch_match_each_alone():
    x0, cond = _rows(4)
    warm = [None, WarmRow(offset=1, frozen=2), None, WarmRow(offset=2, frozen=1)]
    alone = [
        geco_optimize(
            LinearField(), x0[i : i + 1], cond[i : i + 1], PAPER_STEP_SIZES, [30], [0.4], [w]
        )[0][0]
        for i, w in enumerate(warm)
    ]
    field = LinearField()
    opt = GeCOOptimization(field, PAPER_STEP_SIZES)
    opt.join([0, 1], x0[:2], cond[:2], [30, 30], [0.4, 0.4], warm[:2])
    finished = opt.step()
    opt.join([2, 3], x0[2:], cond[2:], [30, 30], [0.4, 0.4], warm[2:])  # joins mid-run
    while opt.active:
        finished += opt.step()
    together = sorted(finished, key=lambda r: r.row_id)
    for a, b in zip(alone, together, strict=True):
        assert a.nfe == b.nfe
        assert torch.allclose(a.actions, b.actions, atol=1e-5)
        assert np.allclose(a.residual_norms, b.residual_norms, atol=1e-5)
    assert opt.rows_evaluated == field.rows == sum(r.nfe for r in together)


def test_cold_rows_run_the_cold_arithmetic_exactly():
    x0, cond = _rows(3)
    before, _ = geco_optimize(LinearField(), x0, cond, PAPER_STEP_SIZES, [30] * 3, [0.4] * 3)
    after, _ = geco_optimize(
        LinearField(), x0, cond, PAPER_STEP_SIZES, [30] * 3, [0.4] * 3, [None, None, None]
    )
    for a, b in zip(before, after, strict=True):
        assert torch.equal(a.actions, b.actions) and a.residual_norms == b.residual_norms


def test_warm_rows_are_validated():
    opt = GeCOOptimization(LinearField(), PAPER_STEP_SIZES)
    x0, cond = _rows(1, horizon=3)
    with pytest.raises(ValueError, match="frozen"):
        opt.join([0], x0, cond, [3], [0.4], [WarmRow(frozen=3)])
    with pytest.raises(ValueError, match="one entry"):
        opt.join([0], x0, cond, [3], [0.4], [None, None])


def test_soft_mask_decays_from_one_towards_zero():
    w = soft_mask(8)
    assert w.shape == (8,) and torch.all(w[1:] < w[:-1]) and 0.0 < w[-1] < w[0] <= 1.0


# --- the policy --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def policy(tiny_checkpoint):
    return GeCOPolicy.from_checkpoint(tiny_checkpoint)


def _obs(label: int = 0):
    return {STATE_KEY: label_state(label, 3), "prompt": f"go to target {label}"}


def _prev(policy, n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.5, 0.5, size=(n, policy.cfg.action.dim)).astype(np.float32)


@pytest.mark.parametrize(
    ("prev", "delay", "key", "message"),
    [
        ("zeros(4)", 0, "prev_actions", "2-D"),
        ("zeros((2, 3))", 0, "prev_actions", "values per action"),
        ("zeros((0, D))", 0, "prev_actions", "1 ≤ n ≤ horizon"),
        ("zeros((H + 1, D))", 0, "prev_actions", "1 ≤ n ≤ horizon"),
        ("nan", 0, "prev_actions", "non-finite"),
        ("strings", 0, "prev_actions", "numeric"),
        ("zeros((2, D))", -1, "inference_delay", "≥ 0"),
        ("zeros((1, D))", 2, "inference_delay", "n = 1"),
        ("zeros((H, D))", "spc+1", "inference_delay", "steps_per_call"),
        ("zeros((2, D))", 1.5, "inference_delay", "integer"),
    ],
)
def test_check_warm_start_refuses_by_name(policy, prev, delay, key, message):
    horizon, dim = policy.cfg.action.horizon, policy.cfg.action.dim
    spc = policy.cfg.action.steps_per_call
    values = {
        "zeros(4)": np.zeros(4),
        "zeros((2, 3))": np.zeros((2, dim + 1)),
        "zeros((0, D))": np.zeros((0, dim)),
        "zeros((H + 1, D))": np.zeros((horizon + 1, dim)),
        "nan": np.full((2, dim), np.nan),
        "strings": np.array([["a"] * dim]),
        "zeros((2, D))": np.zeros((2, dim)),
        "zeros((1, D))": np.zeros((1, dim)),
        "zeros((H, D))": np.zeros((horizon, dim)),
    }
    d = spc + 1 if delay == "spc+1" else delay
    with pytest.raises(ObservationError, match=message) as info:
        policy.check_warm_start(values[prev], d)
    assert info.value.key == key


def test_check_warm_start_returns_a_float32_copy(policy):
    prev = np.zeros((2, policy.cfg.action.dim), dtype=np.float64)
    out = policy.check_warm_start(prev, 1)
    assert out.dtype == np.float32 and out.shape == prev.shape
    prev[0, 0] = 5.0
    assert out[0, 0] == 0.0


@pytest.mark.parametrize("delay", [0, 1, 2])
def test_the_first_d_actions_are_prev_actions_exactly(policy, delay):
    horizon = policy.cfg.action.horizon
    prev = _prev(policy, horizon - 1) + np.float32(1e-7)  # values a round trip would move
    (out,) = policy.infer([PolicyRequest(_obs(), seed=3, prev_actions=prev, inference_delay=delay)])
    assert out.warm_started
    assert out.actions.dtype == np.float32 and out.actions.shape == (horizon, prev.shape[1])
    assert np.array_equal(out.actions[:delay], prev[:delay])
    if delay:
        assert out.actions[:delay].tobytes() == prev[:delay].tobytes()


def test_without_prev_actions_the_call_is_the_cold_call(policy):
    request = PolicyRequest(_obs(1), seed=11, max_steps=7)
    (a,) = policy.infer([request])
    with torch.inference_mode():
        b = _cold_by_hand(policy)
    assert not a.warm_started and a.probe_nfe == 0
    assert np.array_equal(a.actions, b.actions) and a.residual_norms == b.residual_norms
    assert a.ood_score == b.ood_score


def _cold_by_hand(policy):
    """A cold call written out by hand: noise in, the plain descent, no warm start."""
    opt = policy.optimization()
    opt.join([0], policy.initial_noise(11)[None], policy.encode([_obs(1)]), [7], [
        policy.cfg.sampler.tolerance
    ])  # fmt: skip
    rows = []
    while opt.active:
        rows += opt.step()
    plan = policy.plan(PolicyRequest(_obs(1), seed=11, max_steps=7))
    (b,) = policy.outputs([plan], rows, [None], [None])
    return b


def test_inference_delay_without_prev_actions_is_refused(policy):
    with pytest.raises(ObservationError) as info:
        policy.infer([PolicyRequest(_obs(), seed=0, inference_delay=1)])
    assert info.value.key == "inference_delay"


def test_the_probe_row_gives_the_cold_calls_score(policy):
    """With the probe set to the call's own budget, a warm call's OOD score is exactly the
    score the cold call for the same observation and seed would have had."""
    changes = {"ood_score": "probe", "probe": {"max_steps": None}}
    cfg = replace(policy.cfg, sampler={"warm_start": changes})
    full = GeCOPolicy(cfg, policy.model)
    (cold,) = full.infer([PolicyRequest(_obs(2), seed=5)])
    (warm,) = full.infer([PolicyRequest(_obs(2), seed=5, prev_actions=_prev(full, 3))])
    assert warm.warm_started and warm.probe_nfe == cold.nfe
    assert warm.ood_score == pytest.approx(cold.ood_score, rel=1e-5)
    assert warm.ood == cold.ood


def test_a_warm_calls_ood_score_follows_the_configured_design(policy):
    request = PolicyRequest(_obs(), seed=5, prev_actions=_prev(policy, 2), max_steps=6)

    def run(**warm_start):
        cfg = replace(policy.cfg, sampler={"warm_start": warm_start})
        return GeCOPolicy(cfg, policy.model).infer([request])[0]

    short = run(ood_score="probe", probe={"max_steps": 2})
    assert short.probe_nfe == 2 and len(short.probe_residual_norms) == 2
    assert short.ood_score == short.probe_residual_norms[-1]
    assert not short.ood  # no thresholds calibrated for this probe: it never flags
    first = run(ood_score="first_residual")  # the default: free, no probe row
    assert first.probe_nfe == 0 and first.ood_score == first.residual_norms[0]
    final = run(ood_score="final_residual")
    assert final.probe_nfe == 0 and final.ood_score == final.residual_norms[-1]
    assert np.array_equal(first.actions, final.actions)  # the score never moves the actions
    assert np.allclose(first.actions, short.actions, atol=1e-5)  # a batch of 2 rounds apart
    calibrated = run(ood_score="first_residual", ood={"score_threshold": -1.0})
    assert calibrated.ood  # warm calls are judged by the warm thresholds


def test_warm_and_cold_requests_batched_match_each_alone(policy):
    requests = [
        PolicyRequest(_obs(0), seed=1),
        PolicyRequest(_obs(1), seed=2, prev_actions=_prev(policy, 3), inference_delay=1),
        PolicyRequest(_obs(2), seed=3, max_steps=4),
        PolicyRequest(_obs(0), seed=4, prev_actions=_prev(policy, 1, seed=9)),
    ]
    probed = GeCOPolicy(
        replace(policy.cfg, sampler={"warm_start": {"ood_score": "probe"}}), policy.model
    )
    together = probed.infer(requests)
    for request, out in zip(requests, together, strict=True):
        (alone,) = probed.infer([request])
        assert out.nfe == alone.nfe and out.probe_nfe == alone.probe_nfe
        assert out.warm_started == alone.warm_started
        assert np.allclose(out.actions, alone.actions, atol=1e-5)
        assert out.ood_score == pytest.approx(alone.ood_score, rel=1e-5, abs=1e-5)


def test_a_warm_start_from_the_converged_chunk_of_the_same_observation_is_quick(policy):
    """The policy on an analytic field whose zero is a known chunk: restart from a converged
    call's own chunk (robot units in, robot units out)."""
    horizon, dim = policy.cfg.action.horizon, policy.cfg.action.dim
    target = torch.linspace(-0.5, 0.5, horizon * dim).reshape(horizon, dim)
    analytic = GeCOPolicy(policy.cfg, policy.model)
    analytic.field = lambda x, cond: 20.0 * (x - target)
    request = PolicyRequest(_obs(1), seed=8, max_steps=30, tolerance=0.4)
    (cold,) = analytic.infer([request])
    assert cold.converged and cold.nfe > 2
    for delay in (0, 1):
        (warm,) = analytic.infer(
            [
                PolicyRequest(
                    _obs(1),
                    seed=8,
                    max_steps=30,
                    tolerance=0.4,
                    prev_actions=cold.actions,
                    inference_delay=delay,
                )
            ]
        )
        assert warm.converged and warm.nfe <= 2
        assert np.allclose(warm.actions, cold.actions, atol=0.05)


def test_the_contrast_score_reads_early_and_late_residuals(policy):
    """``ood.contrast``: a cold call scores its own r₂ against its final residual; a warm call
    its 3-step cold probe's r₂ against ‖f‖ at the warm iterate (the first evaluation)."""
    import math

    contrast = {
        "early_step": 2,
        "early": {"mean": 1.0, "std": 0.5},
        "late": {"mean": -1.0, "std": 2.0},
    }
    cfg = replace(
        policy.cfg,
        ood={"contrast": contrast, "score_threshold": 0.25},
        sampler={
            "warm_start": {
                "ood_score": "contrast",
                "probe": {"max_steps": 3, "tolerance": 0.0},
                "ood": {"contrast": contrast, "score_threshold": 1e9},
            }
        },
    )
    served = GeCOPolicy(cfg, policy.model)

    def expected(early: float, late: float) -> float:
        return (math.log(late) + 1.0) / 2.0 - (math.log(early) - 1.0) / 0.5

    (cold,) = served.infer([PolicyRequest(_obs(1), seed=3)])
    r = cold.residual_norms
    assert cold.ood_score == pytest.approx(expected(r[2], r[-1]), rel=1e-6)
    assert cold.ood == (cold.ood_score > 0.25)
    (warm,) = served.infer([PolicyRequest(_obs(1), seed=3, prev_actions=_prev(served, 4))])
    assert warm.warm_started and warm.probe_nfe == 3 and len(warm.probe_residual_norms) == 3
    probe, own = warm.probe_residual_norms, warm.residual_norms
    assert warm.ood_score == pytest.approx(expected(probe[2], own[0]), rel=1e-6)
    assert not warm.ood  # judged by the warm threshold
    # The probe starts from the request's noise, as the cold call does: the same first steps.
    assert probe == pytest.approx(r[:3], rel=1e-5)
    # A cold call that stops before r₂ reads its last residual as the early one.
    (short,) = served.infer([PolicyRequest(_obs(1), seed=3, max_steps=1)])
    s = short.residual_norms
    assert short.ood_score == pytest.approx(expected(s[-1], s[-1]), rel=1e-6)


def test_a_warm_calls_default_budget_is_the_warm_starts_own(policy):
    """``sampler.warm_start.max_steps`` / ``tolerance`` fill in a warm call's budget; a cold
    call keeps the sampler's, and a budget the request sets wins either way."""
    cfg = replace(policy.cfg, sampler={"warm_start": {"max_steps": 2, "tolerance": 0.0}})
    budgeted = GeCOPolicy(cfg, policy.model)
    prev = _prev(policy, policy.cfg.action.horizon - policy.cfg.action.steps_per_call)

    def budget(p, prev_actions=None, max_steps=None, tolerance=None):
        request = PolicyRequest(
            _obs(0), prev_actions=prev_actions, max_steps=max_steps, tolerance=tolerance
        )
        plan = p.plan(request)
        return plan.max_steps, plan.tolerance

    assert budget(budgeted, prev) == (2, 0.0)
    assert budget(budgeted) == (cfg.sampler.max_steps, cfg.sampler.tolerance)
    assert budget(budgeted, prev, 5, 1.0) == (5, 1.0)
    assert budget(policy, prev) == (policy.cfg.sampler.max_steps, policy.cfg.sampler.tolerance)
    warm, asked, cold = budgeted.infer(
        [
            PolicyRequest(_obs(0), seed=3, prev_actions=prev),
            PolicyRequest(_obs(0), seed=3, prev_actions=prev, max_steps=4),
            PolicyRequest(_obs(0), seed=3, tolerance=0.0),
        ]
    )
    assert warm.warm_started and warm.nfe == 2  # τ 0: the whole budget
    assert asked.nfe == 4
    assert not cold.warm_started and cold.nfe == cfg.sampler.max_steps
