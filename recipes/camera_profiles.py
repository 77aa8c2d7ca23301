"""The sizes of the camera policy's pipeline (``python -m benchmarks.metaworld.camera``): the
full run that built ``models/geco-metaworld-mt10-camera`` and a quick smoke test."""

from __future__ import annotations

from dataclasses import dataclass

from geco.sim.envs import MT10

#: geco_client's default JPEG quality (``connect(url, image_encoding="jpeg")``, geco-robot).
DEFAULT_QUALITY = 90


@dataclass(frozen=True)
class Profile:
    tasks: tuple[str, ...]
    demos: int  # successful demonstrations per task
    camera: str = "corner3"
    image_size: int = 64
    render_every: int = 4  # a frame before every 4th action: chunk starts (8 per call)
    image_shift: int = 3  # random-shift augmentation, pixels (geco.sim.frames)
    #: Six stride-2 layers take 64 × 64 to 1 × 1, so the encoder's global average pool keeps
    #: where things are (with three, the pool over an 8 × 8 map lost the goal's position).
    channels: tuple[int, ...] = (32, 64, 128, 128, 128, 128)
    hidden_dim: int = 512
    depth: int = 3
    embed_dim: int = 128
    steps: int = 8_000  # ~56 min on two busy cores (419 ms/step)
    #: Then this many steps with JPEG artefacts (geco.sim.frames.jpeg_artefacts): half the
    #: frames through a round trip at a quality drawn from ``jpeg_augment``.
    finetune_steps: int = 2_000
    finetune_lr: float = 1e-4
    jpeg_augment: tuple[int, int] = (50, 95)
    batch_size: int = 256
    lr: float = 3e-4
    warmup_steps: int = 200
    ranks: int = 2  # training processes (DDP), one torch thread each: both cores
    episodes: int = 50  # evaluation episodes per task (the Table 1 layouts: seed 0)
    episode_steps: int = 200
    max_steps: int = 10  # K_max, as the state policy is served
    tolerance: float = 2.0  # τ, as the state policy is served
    #: JPEG qualities each policy is evaluated at (besides raw frames).
    qualities: tuple[int, ...] = (DEFAULT_QUALITY, 50)
    #: Also through JPEG without chroma subsampling (4:4:4) at these qualities.
    full_chroma: tuple[int, ...] = ()
    calibration_demos: int = 10  # per task, held-out layouts: the served OOD threshold
    #: The served OOD calibration (``geco ood --write``: contrast score, per-call thresholds,
    #: episode test) of the bundled policy, and the shifts it is tested on.
    ood_calibration: int = 30  # warm-started episodes per task
    ood_episodes: int = 20  # ID test episodes per task
    ood_task_episodes: int = 10  # per held-out task (task shift)
    ood_shift_episodes: int = 10  # per MT10 task, for each other shift
    ood_shifts: tuple[str, ...] = ("task", "lighting", "sensor")
    workers: int = 2
    #: Episodes stepped side by side per evaluation process: each env has its own renderer
    #: (~160 MB), so 64 per process would take ~10 GB.
    batch: int = 16


FULL = Profile(tasks=tuple(MT10), demos=100)
QUICK = Profile(
    tasks=("reach-v3", "push-v3"),
    demos=3,
    image_size=32,
    channels=(8, 16, 16, 16, 16),
    hidden_dim=64,
    depth=1,
    embed_dim=32,
    steps=60,
    finetune_steps=20,
    batch_size=64,
    lr=1e-3,
    warmup_steps=10,
    ranks=1,
    episodes=2,
    episode_steps=40,
    qualities=(DEFAULT_QUALITY,),
    full_chroma=(),
    calibration_demos=1,
    ood_calibration=3,
    ood_episodes=2,
    ood_task_episodes=2,
    ood_shift_episodes=2,
    ood_shifts=("task", "lighting"),
    workers=1,
    batch=8,
)
