"""The method's claims on the toy multimodal task: modes, adaptive NFE, OOD separation, and
the no-truncation (α = 1) failure."""

import numpy as np
import pytest
import torch

from geco.config import EncoderConfig, MLPConfig, ObjectiveConfig
from geco.data import EpisodeDataset
from geco.ood import auroc
from geco.policy import GeCOPolicy, PolicyRequest
from geco.recipe import config_for_dataset
from geco.toy import MODE_RADIUS, STATE_KEY, label_modes, label_state, make_toy_dataset
from geco.training import TrainConfig, Trainer

LABELS = 3
CALLS_PER_LABEL = 64
HORIZON = 8  # 16-D chunks: in 2-D even the untruncated field happens to settle (measured)


def _train(root, alpha: float):
    data = make_toy_dataset(
        root / "data", episodes_per_label=32, num_labels=LABELS, episode_length=HORIZON
    )
    dataset = EpisodeDataset(data)
    cfg = config_for_dataset(
        dataset,
        network=MLPConfig(hidden_dim=128, depth=2),
        objective=ObjectiveConfig(alpha=alpha),
        encoder=EncoderConfig(embed_dim=32),
        horizon=HORIZON,
        steps_per_call=HORIZON // 2,
    )
    train = TrainConfig(
        steps=1200,
        batch_size=256,
        lr=1e-3,
        warmup_steps=50,
        ema_decay=0.99,
        progress=False,
        save_every=10_000,
    )
    Trainer(cfg, train, dataset, root / "ckpt").run()
    return GeCOPolicy.from_checkpoint(root / "ckpt")


def _plan(policy, states):
    requests = [
        PolicyRequest({STATE_KEY: np.asarray(s, np.float32)}, seed=i) for i, s in enumerate(states)
    ]
    return policy.infer(requests)


@pytest.fixture(scope="module")
def geco_policy(tmp_path_factory):
    return _train(tmp_path_factory.mktemp("toy_geco"), alpha=0.8)


def test_optimisation_lands_on_the_modes_not_between_them(geco_policy):
    for label in range(LABELS):
        outs = _plan(geco_policy, [label_state(label, LABELS)] * CALLS_PER_LABEL)
        chunks = np.stack([o.actions for o in outs])  # [n, T, 2]; demos hold one point
        modes = label_modes(label, LABELS)  # [2, 2]
        # Distance of a whole chunk to a mode: its worst step.
        per_mode = np.linalg.norm(chunks[:, :, None] - modes[None, None], axis=-1).max(axis=1)
        nearest = per_mode.min(axis=1)
        assert (nearest < 0.1).mean() >= 0.9, f"label {label}: mode accuracy too low"
        actions = chunks.mean(axis=1)
        # The mean of the two modes is the origin; nothing should settle there.
        assert (np.linalg.norm(actions, axis=1) < MODE_RADIUS / 2).mean() <= 0.05
        # Both modes are used: GeCO keeps the multimodality.
        picks = per_mode.argmin(axis=1)
        assert 0.2 <= picks.mean() <= 0.8


def test_mean_nfe_is_well_below_the_budget(geco_policy):
    states = [label_state(label, LABELS) for label in range(LABELS)] * 32
    outs = _plan(geco_policy, states)
    nfe = np.array([o.nfe for o in outs])
    budget = geco_policy.cfg.sampler.max_steps
    assert nfe.mean() <= 0.6 * budget
    assert np.mean([o.converged for o in outs]) >= 0.9
    assert nfe.min() < nfe.max()  # compute adapts per sample


def test_shifted_condition_scores_higher_than_in_distribution(geco_policy):
    in_dist = _plan(geco_policy, [label_state(i % LABELS, LABELS) for i in range(96)])
    rng = np.random.default_rng(0)
    shifted = 3.0 * rng.normal(size=(96, 2)).astype(np.float32) + np.array([3.0, 3.0])
    out_dist = _plan(geco_policy, list(shifted))
    id_scores = [o.ood_score for o in in_dist]
    ood_scores = [o.ood_score for o in out_dist]
    assert np.median(ood_scores) > 1.5 * np.median(id_scores)
    assert auroc(id_scores, ood_scores) >= 0.85


def test_no_truncation_loses_the_equilibrium(tmp_path, geco_policy):
    # α = 1.0 is plain time-unconditional flow matching: its field keeps an O(λ) magnitude
    # near the data instead of vanishing there, so the optimiser often runs out of budget.
    plain = _train(tmp_path, alpha=1.0)
    states = [label_state(i % LABELS, LABELS) for i in range(96)]
    geco_outs = _plan(geco_policy, states)
    plain_outs = _plan(plain, states)
    geco_converged = np.mean([o.converged for o in geco_outs])
    assert np.mean([o.converged for o in plain_outs]) <= geco_converged - 0.2
    assert np.mean([o.nfe for o in plain_outs]) >= 1.8 * np.mean([o.nfe for o in geco_outs])


def test_rows_evaluated_equals_sum_of_nfe_through_the_policy(geco_policy):
    # The eager field, whose module calls a hook sees (a frozen field is one traced graph).
    policy = GeCOPolicy(geco_policy.cfg, geco_policy.model)
    rows = []
    hook = policy.model.network.register_forward_hook(
        lambda module, args, output: rows.append(args[0].shape[0])
    )
    try:
        before = policy.rows_evaluated
        outs = policy.infer(
            [
                PolicyRequest({STATE_KEY: label_state(0, LABELS)}, seed=1),
                PolicyRequest({STATE_KEY: label_state(1, LABELS)}, seed=2, max_steps=2),
                PolicyRequest({STATE_KEY: label_state(2, LABELS)}, seed=3, tolerance=1e6),
                PolicyRequest({STATE_KEY: np.array([4.0, 4.0], np.float32)}, seed=4),
            ]
        )
    finally:
        hook.remove()
    nfe = [o.nfe for o in outs]
    assert sum(rows) == sum(nfe) == policy.rows_evaluated - before
    assert nfe[1] <= 2 and nfe[2] == 1
    assert len(rows) == max(nfe)  # one batched evaluation per step, shrinking as rows leave
    assert rows == sorted(rows, reverse=True)


def test_same_observation_and_seed_give_identical_actions(geco_policy):
    obs = {STATE_KEY: label_state(1, LABELS)}
    a = geco_policy.infer([PolicyRequest(obs, seed=7)])[0]
    b = geco_policy.infer([PolicyRequest(obs, seed=7)])[0]
    assert np.array_equal(a.actions, b.actions) and a.nfe == b.nfe
    c = geco_policy.infer([PolicyRequest(obs, seed=8)])[0]
    assert not np.array_equal(a.actions, c.actions)
    # The same seed inside a larger batch of other requests gives the same plan.
    others = [PolicyRequest({STATE_KEY: label_state(2, LABELS)}, seed=s) for s in range(5)]
    d = geco_policy.infer([*others, PolicyRequest(obs, seed=7)])[-1]
    assert d.nfe == a.nfe
    assert np.allclose(d.actions, a.actions, atol=1e-5)


def test_residual_norms_and_score_are_consistent(geco_policy):
    (out,) = geco_policy.infer([PolicyRequest({STATE_KEY: label_state(0, LABELS)}, seed=3)])
    assert len(out.residual_norms) == out.nfe
    assert out.ood_score == out.residual_norms[-1]
    if out.converged:
        assert out.ood_score < geco_policy.cfg.sampler.tolerance
    assert torch.get_num_threads() >= 1


def test_condition_is_encoded_once_per_planning_call(geco_policy):
    encodes = []
    hook = geco_policy.model.encoder.register_forward_hook(
        lambda module, args, output: encodes.append(output.shape[0])
    )
    try:
        outs = _plan(geco_policy, [label_state(i % LABELS, LABELS) for i in range(5)])
    finally:
        hook.remove()
    assert encodes == [5]
    assert max(o.nfe for o in outs) > 1  # while the field ran several steps
