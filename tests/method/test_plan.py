"""The plan of every call kind: rows, budgets, score rule and calibration, decided up front."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geco.config import OODConfig, replace
from geco.model import GeCOModel
from geco.plan import CALL_KINDS, CallKind
from geco.policy import GeCOPolicy, PolicyRequest
from geco.scores import FirstResidual, FlowMatchingProxy, OwnTrace, ProbeTrace, WarmContrast
from geco.toy import STATE_KEY, label_state
from geco_client.episode import CALL_KINDS as CLIENT_CALL_KINDS


@pytest.fixture(scope="module")
def policy(tiny_checkpoint):
    return GeCOPolicy.from_checkpoint(tiny_checkpoint)


def _with_warm_start(policy: GeCOPolicy, **warm_start) -> GeCOPolicy:
    return GeCOPolicy(replace(policy.cfg, sampler={"warm_start": warm_start}), policy.model)


def _request(policy: GeCOPolicy, kind: str, **kwargs) -> PolicyRequest:
    obs = {STATE_KEY: label_state(1, 3), "prompt": "go to target 1"}
    prev = np.full((3, policy.cfg.action.dim), 0.1, dtype=np.float32)
    warm = {"prev_actions": prev} if kind.startswith("warm") else {}
    delay = {"inference_delay": 1} if kind == "warm_prefix" else {}
    return PolicyRequest(obs, episode_start=kind == "first", **warm, **delay, **kwargs)


def test_the_kinds_are_spelled_as_the_client_spells_them():
    assert CALL_KINDS == CLIENT_CALL_KINDS == ("first", "cold", "warm", "warm_prefix")


@pytest.mark.parametrize("kind", CALL_KINDS)
def test_a_plain_models_plan_per_kind(policy, kind):
    """The tiny model: cold defaults for cold kinds, the warm start's for warm ones; a probe
    row only where the warm score reads one."""
    probed = _with_warm_start(
        policy, ood_score="probe", max_steps=3, tolerance=0.1, probe={"max_steps": 4}
    )
    plan = probed.plan(_request(probed, kind, seed=7))
    sampler = probed.cfg.sampler
    assert plan.kind == CallKind(kind) and plan.seed == 7
    if CallKind(kind).warm:
        assert (plan.max_steps, plan.tolerance) == (3, pytest.approx(0.1))
        assert plan.row_count == 2 and plan.probe is not None
        assert (plan.probe.max_steps, plan.probe.tolerance) == (
            4,
            sampler.warm_start.probe.tolerance,
        )
        assert isinstance(plan.score, ProbeTrace) and plan.score.needs_probe
        assert plan.warm is not None and plan.warm.inference_delay == (kind == "warm_prefix")
        assert plan.calibration == probed.calibration(CallKind.WARM)
    else:
        assert (plan.max_steps, plan.tolerance) == (sampler.max_steps, sampler.tolerance)
        assert plan.row_count == 1 and plan.probe is None and plan.warm is None
        assert isinstance(plan.score, OwnTrace)
        assert plan.calibration is probed.cfg.ood


def test_a_budget_the_request_sets_wins_for_every_row_but_the_probe(policy):
    probed = _with_warm_start(policy, ood_score="contrast", probe={"max_steps": 3})
    plan = probed.plan(_request(probed, "warm", max_steps=6, tolerance=0.0))
    assert (plan.max_steps, plan.tolerance) == (6, 0.0)
    assert plan.probe is not None and plan.probe.max_steps == 3
    assert isinstance(plan.score, WarmContrast)


def test_the_probe_takes_the_calls_budget_when_it_has_none(policy):
    probed = _with_warm_start(policy, ood_score="probe", probe={"max_steps": None})
    plan = probed.plan(_request(probed, "warm", max_steps=5, tolerance=0.2))
    assert plan.probe is not None
    assert (plan.probe.max_steps, plan.probe.tolerance) == (5, 0.2)
    # ... and then a warm call is judged by the cold thresholds: its score is the cold call's.
    assert plan.calibration is probed.cfg.ood


@pytest.mark.parametrize(
    ("ood_score", "rule"), [("first_residual", FirstResidual), ("final_residual", None)]
)
def test_warm_scores_without_a_probe_take_one_row(policy, ood_score, rule):
    plain = _with_warm_start(policy, ood_score=ood_score)
    plan = plain.plan(_request(plain, "warm"))
    assert plan.row_count == 1 and not plan.score.needs_probe
    assert plan.score.name == ood_score
    if rule is not None:
        assert isinstance(plan.score, rule)
    # No warm thresholds calibrated: the warm flag never fires rather than use the cold ones.
    assert plan.calibration == OODConfig()


def test_warm_thresholds_judge_warm_kinds(policy):
    warm_ood = OODConfig(score_threshold=1.5)
    model = _with_warm_start(policy, ood={"score_threshold": 1.5})
    assert model.calibration(CallKind.WARM) == warm_ood
    assert model.calibration(CallKind.WARM_PREFIX) == warm_ood
    assert model.calibration(CallKind.COLD) is model.cfg.ood
    assert model.calibration(CallKind.FIRST) is model.cfg.ood


def test_the_bundled_model_plans_a_warm_call_with_its_contrast_probe():
    model = GeCOPolicy.from_checkpoint("models/geco-metaworld-mt10")
    obs = {
        "observation/state": np.zeros(39, np.float32),
        "prompt": model.cfg.observation.prompts[0],
    }
    prev = np.zeros((8, 4), np.float32)
    warm = model.plan(PolicyRequest(obs, prev_actions=prev))
    assert warm.kind is CallKind.WARM and warm.row_count == 2
    assert isinstance(warm.score, WarmContrast)
    assert (warm.max_steps, warm.probe.max_steps) == (2, 3)
    cold = model.plan(PolicyRequest(obs))
    assert cold.kind is CallKind.COLD and cold.row_count == 1 and cold.max_steps == 10


def test_rectified_flow_plans_one_row_of_fixed_steps(policy):
    cfg = replace(policy.cfg, objective={"kind": "rf"}, network={"time_conditioning": True})
    torch.manual_seed(0)
    rf = GeCOPolicy(cfg, GeCOModel(cfg))
    for kind in CALL_KINDS:
        plan = rf.plan(_request(rf, kind))
        assert plan.row_count == 1 and plan.max_steps == cfg.sampler.rf_steps
        assert isinstance(plan.score, FlowMatchingProxy) and plan.kind == CallKind(kind)
    assert not rf.variant.stops_early and not rf.executor().joins_mid_run


def test_the_output_carries_its_plans_kind(policy):
    for kind in CALL_KINDS:
        (out,) = policy.infer([_request(policy, kind, seed=3)])
        assert out.kind == CallKind(kind) and out.warm_started == CallKind(kind).warm
