"""The two sizes of the Meta-World benchmark: ``FULL`` (about 90 minutes on 2 cores) and
``QUICK`` (a smoke test of every stage, about 1–2 minutes)."""

from __future__ import annotations

from dataclasses import dataclass, field

from geco.sim.envs import HELD_OUT, MT10


@dataclass(frozen=True)
class Profile:
    name: str
    model_name: str  # of the main GeCO checkpoint (the bundled default for the full run)
    tasks: tuple[str, ...]
    ood_tasks: tuple[str, ...]
    demos: int  # successful demonstrations per task
    train_steps: int
    batch_size: int = 256
    lr: float = 3e-4
    warmup_steps: int = 200
    ema_decay: float = 0.999
    network: dict[str, int] = field(default_factory=lambda: {"hidden_dim": 512, "depth": 3})
    embed_dim: int = 128
    episodes: int = 50  # per task, table 1
    ablation_episodes: int = 20  # per task, the α and τ tables
    ood_episodes: int = 20  # ID test episodes per task and episodes per held-out task
    ood_calibration_episodes: int = 10  # per ID task
    episode_steps: int = 200  # T_total (DP3's Meta-World horizon)
    k_max: tuple[int, ...] = (5, 10, 20, 30)
    rf_steps: tuple[int, ...] = (5, 10, 20)
    alphas: tuple[float, ...] = (0.0, 0.4, 0.8, 1.0)
    taus: tuple[float, ...] = (0.4, 1.0, 2.0, 4.0, 8.0, 16.0)
    # τ* = the largest τ within this much mean success of the best. 0.03 (the first full run)
    # let τ* = 16 give up 0.02 of success for 0.4 NFE; ties only (0) keeps τ* at the knee.
    tau_slack: float = 0.0
    ablation_k: int = 20  # K_max of the α and τ tables
    ood_k: int = 10  # K_max of the OOD experiment (the paper's)
    workers: int = 2  # training lanes and evaluation processes
    batch: int = 64  # envs stepped side by side per evaluation process


FULL = Profile(
    name="full",
    model_name="geco-metaworld-mt10",
    tasks=tuple(MT10),
    ood_tasks=tuple(HELD_OUT),
    demos=50,
    train_steps=20_000,
)

QUICK = Profile(
    name="quick",
    model_name="geco-metaworld-quick",
    tasks=("reach-v3", "push-v3"),
    ood_tasks=("button-press-v3", "faucet-open-v3"),
    demos=10,
    train_steps=1500,
    batch_size=128,
    lr=1e-3,
    warmup_steps=30,
    network={"hidden_dim": 128, "depth": 2},
    embed_dim=64,
    episodes=4,
    ablation_episodes=3,
    ood_episodes=3,
    ood_calibration_episodes=3,
    episode_steps=100,
    taus=(1.0, 4.0, 8.0),
    workers=1,
    batch=32,
)
