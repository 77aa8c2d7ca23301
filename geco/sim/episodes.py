"""What a closed-loop evaluation is made of: its settings, episodes and per-episode results,
and the pool of simulator envs the rollout loops (``geco.sim.rollout``, ``geco.sim.chunking``)
share within a process."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from geco.sim.envs import EVAL_SEED_BASE, TaskEnv
from geco.sim.shifts import check_shift

CALL_SEED_STRIDE = 1024  # > the most planning calls an episode can make (500 / 1)
_IDLE: dict[str, list[TaskEnv]] = {}  # idle envs of this process, reused across rollouts


@dataclass(frozen=True)
class Chunking:
    """How a new chunk takes over from the one executing (``geco.sim.chunking``).

    ``delay`` d: the robot executes d more actions of its current chunk while a call computes
    (the reply is aligned to the observation's step, so the new chunk starts at its index d).
    ``mode``: ``naive`` switches to the new chunk; ``average`` blends the overlap as LeRobot's
    async ``weighted_average`` (``old_weight``·old + (1 − old_weight)·new); ``warm`` sends the
    unexecuted actions as ``prev_actions`` with ``inference_delay = d`` (GeCO's held prefix;
    rectified flow's SDEdit start)."""

    mode: str = "naive"  # "naive" | "average" | "warm"
    delay: int = 0
    old_weight: float = 0.3
    #: K_max the robot asks for on its warm calls (``max_steps`` with ``prev_actions``);
    #: None: the evaluation's (or the checkpoint's) budget, as on cold calls.
    warm_max_steps: int | None = None
    warm_tolerance: float | None = None  # τ the robot asks for on its warm calls

    def __post_init__(self) -> None:
        if self.mode not in ("naive", "average", "warm"):
            raise ValueError(f"mode must be naive, average or warm, got {self.mode!r}")
        if self.delay < 0 or not 0.0 <= self.old_weight <= 1.0:
            raise ValueError("delay must be ≥ 0 and old_weight in [0, 1]")
        if self.warm_max_steps is not None and self.warm_max_steps < 1:
            raise ValueError(f"warm_max_steps must be ≥ 1, got {self.warm_max_steps}")


@dataclass(frozen=True)
class EvalSettings:
    tasks: tuple[str, ...]
    episodes: int = 10  # per task
    seed: int = 0  # offset of the layout seeds above EVAL_SEED_BASE
    max_steps: int | None = None  # K_max (GeCO) / Euler steps (rf) override
    tolerance: float | None = None  # τ override
    episode_steps: int = 200  # T_total: the horizon of an episode
    batch: int = 64  # episodes stepped side by side per process
    workers: int = 1  # evaluation processes (each with one torch thread when > 1)
    trace: bool = False  # keep every call's residual norms (the OOD experiment needs them)
    progress: bool = True
    chunking: Chunking | None = None  # None: rollout's plain loop (naive switching, d = 0)
    #: Camera policies: each rendered frame goes through JPEG at this quality before the
    #: policy sees it (None: the raw frame). Frames are rendered at planning calls only.
    jpeg_quality: int | None = None
    jpeg_subsampling: str = "4:2:0"  # the JPEG's chroma subsampling (or 4:2:2, 4:4:4)

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.batch < 1 or self.workers < 1 or self.seed < 0:
            raise ValueError("episodes, batch and workers must be ≥ 1 and seed ≥ 0")
        if not 1 <= self.episode_steps <= 500:
            raise ValueError(f"episode_steps must lie in [1, 500], got {self.episode_steps}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be ≥ 1, got {self.max_steps}")
        if self.tolerance is not None and self.tolerance < 0:
            raise ValueError(f"tolerance must be ≥ 0, got {self.tolerance}")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must lie in [1, 100], got {self.jpeg_quality}")


@dataclass(frozen=True)
class EpisodeSpec:
    task: str
    seed: int  # the layout seed
    shift: str = "none"  # geco.sim.shifts: how the scene or the observation is shifted


@dataclass
class EpisodeResult:
    task: str
    seed: int
    success: bool = False
    steps: int = 0
    nfe: list[int] = field(default_factory=list)  # per planning call
    scores: list[float] = field(default_factory=list)  # per call: ood_score
    converged: int = 0  # calls whose ‖f‖ fell below τ
    residuals: list[list[float]] | None = None  # per call: r_k (with trace=True)
    seconds: float = 0.0  # its share of planning time plus its own env stepping
    # With ``EvalSettings.chunking`` (geco.sim.chunking):
    jumps: list[float] = field(default_factory=list)  # per chunk boundary, robot units
    probe_nfe: list[int] = field(default_factory=list)  # per call: the probe row's NFE
    warm: int = 0  # calls answered warm-started
    inner_jump_sum: float = 0.0  # Σ ‖a_{t+1} − a_t‖ over consecutive actions of one chunk
    inner_pairs: int = 0  # how many such pairs (the smoothness the boundary jump compares to)
    probe_residuals: list[list[float]] | None = None  # per call: the probe's r_k (trace=True)
    shift: str = "none"  # the spec's shift (geco.sim.shifts)


def episode_specs(
    tasks: Sequence[str], episodes: int, seed: int = 0, first: int = 0, shift: str = "none"
) -> list[EpisodeSpec]:
    """Episodes ``first … first + episodes − 1`` of each task, interleaved across tasks (so a
    batch mixes tasks and each process needs only about ``batch`` envs)."""
    for task in tasks:
        if shift != "none":
            check_shift(shift, task)
    return [
        EpisodeSpec(task, EVAL_SEED_BASE + seed + first + i, shift)
        for i in range(episodes)
        for task in tasks
    ]


def take_env(task: str) -> TaskEnv:
    """An idle env of ``task`` from this process's pool (a new one when none is idle)."""
    idle = _IDLE.setdefault(task, [])
    return idle.pop() if idle else TaskEnv(task)


def return_env(task: str, env: TaskEnv) -> None:
    """Hand ``env`` (of ``task``) back to the pool once its episode is over."""
    _IDLE.setdefault(task, []).append(env)
