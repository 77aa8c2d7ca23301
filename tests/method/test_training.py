"""Training loop: exact resume, determinism, DDP under torchrun, and the shared backbone."""

import itertools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from geco.checkpoint import load_config, load_state_dict
from geco.config import EncoderConfig, MLPConfig, ObjectiveConfig
from geco.data import EpisodeDataset
from geco.finetune import finetune
from geco.objectives import warm_pair
from geco.policy import GeCOPolicy, PolicyRequest
from geco.recipe import config_for_dataset
from geco.toy import STATE_KEY, label_state, make_toy_dataset
from geco.training import STATE_DIR, TrainConfig, Trainer, learning_rate

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = make_toy_dataset(
        tmp_path_factory.mktemp("train") / "data", episodes_per_label=8, with_prompt=True
    )
    return EpisodeDataset(path)


def _config(dataset, objective="geco", dropout=0.1):
    return config_for_dataset(
        dataset,
        network=MLPConfig(
            hidden_dim=32, depth=2, dropout=dropout, time_conditioning=objective == "rf"
        ),
        objective=ObjectiveConfig(kind=objective),
        encoder=EncoderConfig(embed_dim=16, prompt_dropout=0.3),
        horizon=4,
        steps_per_call=2,
    )


def _train_config(**kw):
    base = dict(steps=12, batch_size=16, lr=1e-3, warmup_steps=3, save_every=4, progress=False)
    return TrainConfig(**(base | kw))


def _optimizer_tensors(trainer):
    return {
        f"{pid}.{name}": t
        for pid, slots in trainer.optimizer.state_dict()["state"].items()
        for name, t in slots.items()
    }


def test_resume_reaches_the_same_result_as_an_uninterrupted_run(dataset, tmp_path):
    cfg = _config(dataset)
    straight = Trainer(cfg, _train_config(), dataset, tmp_path / "straight")
    straight.run()

    interrupted = Trainer(cfg, _train_config(), dataset, tmp_path / "resumed")
    interrupted.run(stop_at=5)
    assert (tmp_path / "resumed" / STATE_DIR / "state.json").is_file()
    assert load_config(tmp_path / "resumed").provenance["steps"] == 5
    resumed = Trainer(cfg, _train_config(), dataset, tmp_path / "resumed")
    resumed.run(resume=True)
    assert resumed.step == 12

    for key, value in straight.model.state_dict().items():
        assert torch.equal(value, resumed.model.state_dict()[key]), key
    a, b = _optimizer_tensors(straight), _optimizer_tensors(resumed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ema_a = load_state_dict(tmp_path / "straight")
    ema_b = load_state_dict(tmp_path / "resumed")
    assert all(torch.equal(ema_a[k], ema_b[k]) for k in ema_a)


def test_same_seed_same_weights_different_seed_different(dataset, tmp_path):
    cfg = _config(dataset)
    runs = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        Trainer(cfg, _train_config(steps=4, seed=seed), dataset, tmp_path / name).run()
        runs.append(load_state_dict(tmp_path / name))
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    assert not all(torch.equal(runs[0][k], runs[2][k]) for k in runs[0])


def test_resume_refuses_a_different_config(dataset, tmp_path):
    Trainer(_config(dataset), _train_config(steps=2), dataset, tmp_path / "run").run()
    other = _config(dataset, dropout=0.0)
    with pytest.raises(Exception, match="different model config"):
        Trainer(other, _train_config(steps=4), dataset, tmp_path / "run").run(resume=True)


def test_learning_rate_warms_up_then_decays_to_zero():
    cfg = _train_config(steps=100, warmup_steps=10, lr=1.0)
    lrs = [learning_rate(s, cfg) for s in range(100)]
    assert lrs[0] == pytest.approx(0.1) and lrs[9] == pytest.approx(1.0)
    assert all(b <= a for a, b in itertools.pairwise(lrs[9:]))
    assert learning_rate(100, cfg) == pytest.approx(0.0, abs=1e-12)


def test_training_reduces_the_loss(dataset, tmp_path):
    train = _train_config(steps=200, batch_size=64, warmup_steps=10)
    trainer = Trainer(_config(dataset, dropout=0.0), train, dataset, tmp_path)
    losses = [trainer.train_step(s) for s in range(200)]
    assert np.mean(losses[-20:]) < 0.75 * np.mean(losses[:10])


def test_rectified_flow_and_geco_share_the_backbone_and_plug_and_play(dataset, tmp_path):
    rf_dir, geco_dir = tmp_path / "rf", tmp_path / "geco"
    Trainer(_config(dataset, "rf"), _train_config(steps=6), dataset, rf_dir).run()
    rf = GeCOPolicy.from_checkpoint(rf_dir)
    obs = {STATE_KEY: label_state(0, 3), "prompt": "go to target 0"}
    outs = rf.infer([PolicyRequest(obs, seed=1), PolicyRequest(obs, seed=2, max_steps=3)])
    assert [o.nfe for o in outs] == [rf.cfg.sampler.rf_steps, 3]
    assert rf.rows_evaluated == rf.cfg.sampler.rf_steps + 3
    assert all(np.isfinite(o.ood_score) and o.ood_score >= 0 for o in outs)

    # Fine-tuning starts from the RF weights, with the time input fixed at 0.
    finetune(rf_dir, dataset, geco_dir, _train_config(steps=1, lr=1e-12, warmup_steps=0))
    geco = GeCOPolicy.from_checkpoint(geco_dir)
    assert type(geco.model.network) is type(rf.model.network)
    assert geco.cfg.objective.kind == "geco" and geco.cfg.objective.fixed_time == 0.0
    assert geco.cfg.network.time_conditioning
    rf_weights, geco_weights = load_state_dict(rf_dir), load_state_dict(geco_dir)
    assert rf_weights.keys() == geco_weights.keys()
    assert all(torch.allclose(rf_weights[k], geco_weights[k], atol=1e-6) for k in rf_weights)
    x, cond = torch.randn(2, 4, 2), torch.randn(2, geco.model.encoder.num_tokens, 16)
    with torch.no_grad():
        assert torch.allclose(
            geco.model.geco_field(x, cond), rf.model.rf_field(x, cond, torch.zeros(2)), atol=1e-5
        )
    (out,) = geco.infer([PolicyRequest(obs, seed=1, max_steps=5)])
    assert 1 <= out.nfe <= 5 and out.actions.shape == (4, 2)


def test_warm_rows_keep_the_cold_stream_and_train_the_warm_iterate(dataset, tmp_path):
    """A batch with warm rows draws them after the cold pair; warm-start fine-tuning of a GeCO
    checkpoint keeps its sampler and prompts and learns to land a warm iterate in one step."""
    cold_cfg = _config(dataset, dropout=0.0)
    base = tmp_path / "base"
    Trainer(cold_cfg, _train_config(steps=100, batch_size=64), dataset, base).run()
    model = GeCOPolicy.from_checkpoint(base).model
    batch, actions = Trainer(cold_cfg, _train_config(), dataset, tmp_path / "x").batch(0)
    warm_model = type(model)(load_config(base).model_copy(deep=True))
    warm_model.load_state_dict(model.state_dict())
    warm_model.eval()  # as the loaded one: no prompt dropout
    warm_model.cfg = warm_model.cfg.model_copy(
        update={"objective": ObjectiveConfig(warm_fraction=1e-9)}
    )
    generator = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    with torch.no_grad():  # no row drawn warm: the same loss from the same stream
        assert float(model(batch, actions, generator())) == pytest.approx(
            float(warm_model(batch, actions, generator()))
        )

    def landing_error(checkpoint: Path) -> float:
        """How far one η = (1 − α)/λ step from warm iterates leaves the chunks."""
        policy = GeCOPolicy.from_checkpoint(checkpoint)
        noise = torch.randn(actions.shape, generator=torch.Generator().manual_seed(1))
        sigma, held = torch.full((actions.shape[0],), 0.2), torch.full((actions.shape[0],), 2)
        x, _ = warm_pair(actions, noise, sigma, held, 4.0, 0.8)
        with torch.no_grad():
            cond = policy.model.encode(batch)
            landed = x - 0.05 * policy.model.geco_field(x, cond)
        return float((landed - actions).pow(2).mean())

    tuned = tmp_path / "tuned"
    finetune(base, dataset, tuned, _train_config(steps=100, batch_size=64), warm_fraction=0.5)
    cfg = load_config(tuned)
    assert cfg.objective.warm_fraction == 0.5
    assert cfg.sampler == load_config(base).sampler
    assert cfg.observation == load_config(base).observation
    assert cfg.provenance["finetuned_from"] == str(base) and cfg.provenance["base_steps"] == 100
    control = tmp_path / "control"  # the same budget on x_γ alone
    finetune(base, dataset, control, _train_config(steps=100, batch_size=64), warm_fraction=0.0)
    assert load_config(control).objective.warm_fraction == 0.0
    assert landing_error(tuned) < 0.8 * landing_error(control)  # measured: 0.71


def test_unknown_prompt_maps_to_the_null_token(dataset, tmp_path):
    Trainer(_config(dataset), _train_config(steps=2), dataset, tmp_path).run()
    policy = GeCOPolicy.from_checkpoint(tmp_path)
    assert policy.preparer.prompt_id("go to target 1") == 2
    assert policy.preparer.prompt_id("do a backflip") == 0
    (out,) = policy.infer([PolicyRequest({STATE_KEY: label_state(0, 3), "prompt": "?"}, seed=0)])
    assert out.actions.shape == (4, 2)


@pytest.mark.slow
def test_two_process_ddp_run(dataset, tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT), str(ROOT / "server"), str(ROOT / "client"), env.get("PYTHONPATH", "")]
    )
    env["OMP_NUM_THREADS"] = "1"
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "geco.cli",
        "train",
        "--data",
        str(dataset.path),
        "--output",
        str(out),
        "--steps",
        "3",
        "--batch-size",
        "16",
        "--horizon",
        "4",
        "--embed-dim",
        "16",
        "--network-config",
        '{"hidden_dim": 32, "depth": 1}',
        "--no-progress",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cfg = load_config(out)
    assert cfg.provenance["world_size"] == 2 and cfg.provenance["steps"] == 3
    GeCOPolicy.from_checkpoint(out)
