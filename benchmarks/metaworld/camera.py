"""A camera policy for Meta-World MT10: one rendered camera + proprioception + the prompt.

collect (expert demos, the camera rendered before every 4th action, the state cut to hand xyz
+ gripper) → train (GeCO α=0.8, the MLP field over a small CNN's token, chunks starting at
rendered frames only, two DDP processes of one thread) → fine-tune with JPEG artefacts (half
the frames through a JPEG round trip at a random quality, so that a robot sending JPEG costs
nothing) → calibrate the OOD threshold → evaluate on the Table 1 layouts (frames rendered at
planning calls only), each policy raw and through JPEG, beside the bundled state policy on the
same layouts → ``CAMERA.md`` and ``results.json``. The fine-tuned policy is the one bundled.

Usage: ``python benchmarks/metaworld/camera.py [--quick] [--out DIR] [--resume] [--md PATH]
[--steps N] [--trained DIR]``. ``--quick`` runs every stage at a tiny scale (CI, well under a
minute); ``--trained`` takes a trained camera checkpoint (e.g. an earlier bundle) as the
train stage's result.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import shlex
import socket
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from geco.sim.camera import offscreen

offscreen()  # before anything imports mujoco: evaluation workers inherit it

import torch  # noqa: E402

from geco.calibration import calibrate_checkpoint  # noqa: E402
from geco.checkpoint import load_config, load_state_dict, save_checkpoint  # noqa: E402
from geco.config import EncoderConfig, GeCOConfig, MLPConfig, SamplerConfig  # noqa: E402
from geco.config import replace as replace_config  # noqa: E402
from geco.data import EpisodeDataset  # noqa: E402
from geco.encoders import to_separate_unknown  # noqa: E402
from geco.finetune import finetune  # noqa: E402
from geco.recipe import config_for_dataset  # noqa: E402
from geco.sim.collect import collect  # noqa: E402
from geco.sim.envs import HELD_OUT, MT10  # noqa: E402
from geco.sim.evaluate import EvalPool, evaluate, write_eval  # noqa: E402
from geco.sim.frames import RenderedSteps  # noqa: E402
from geco.sim.planner import PlannerSpec  # noqa: E402
from geco.sim.rollout import EvalSettings  # noqa: E402
from geco.sim.shift_bench import (  # noqa: E402
    ShiftSettings,
    run_shift_benchmark,
    write_report,
    write_served,
)
from geco.sim.shift_bench import markdown as ood_markdown  # noqa: E402
from geco.training import TrainConfig, Trainer  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
STATE_MODEL = ROOT / "models" / "geco-metaworld-mt10"
#: geco_client's default JPEG quality (``connect(url, image_encoding="jpeg")``, geco-robot).
DEFAULT_QUALITY = 90
#: ``--md``: what follows this line in an existing page (hand-written findings) is kept.
NOTES = "<!-- notes: kept when the page is rewritten -->"
BUNDLE_SUCCESS = 0.7  # the mean success a camera policy needs to be bundled (issue 16)
BUNDLE = ROOT / "models" / "geco-metaworld-mt10-camera"
CALIBRATION_SEED = 500_000  # demonstration layouts disjoint from training's (seeds 0, 1, …)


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


def collect_stage(
    p: Profile, out: Path, resume: bool, name: str = "train", demos: int = 0, seed: int = 0
) -> dict[str, Any]:
    folder, record = out / "data" / name, out / f"collect-{name}.json"
    if resume and (folder / "dataset.json").is_file():
        kept = json.loads(record.read_text()) if record.is_file() else {}
        return {**kept, "output": str(folder), "reused": True}
    summary = collect(
        p.tasks,
        demos or p.demos,
        folder,
        seed=seed,
        workers=p.workers,
        progress=False,
        cameras=(p.camera,),
        image_size=p.image_size,
        render_every=p.render_every,
        proprio=True,
    )
    record.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def train_stage(p: Profile, out: Path, resume: bool) -> dict[str, Any]:
    """Train the camera policy on ``p.ranks`` DDP processes of one torch thread each (on a
    shared machine, one process with two intra-op threads stalls at every op whenever
    either core is taken); ``resume`` continues a stopped run (``train_state``)."""
    dataset = EpisodeDataset(out / "data" / "train")
    rows = RenderedSteps(dataset, shift=p.image_shift)
    cfg = config_for_dataset(
        dataset,
        network=MLPConfig(hidden_dim=p.hidden_dim, depth=p.depth),
        encoder=EncoderConfig(embed_dim=p.embed_dim, image_channels=p.channels),
        sampler=SamplerConfig(max_steps=p.max_steps, tolerance=p.tolerance),
        name="geco-metaworld-mt10-camera",
    )
    train = TrainConfig(
        steps=p.steps,
        batch_size=p.batch_size,
        lr=p.lr,
        warmup_steps=p.warmup_steps,
        save_every=500,
        progress=False,
    )
    folder = out / "checkpoints" / "camera"
    job = TrainJob(cfg, train, out / "data" / "train", folder, shift=p.image_shift)
    return _run_job(p, job, out / "train.json", resume, len(rows), len(dataset))


def use_trained(out: Path, source: Path, resume: bool) -> dict[str, Any]:
    """``source`` (a trained camera checkpoint) as the train stage's result."""
    folder, record = out / "checkpoints" / "camera", out / "train.json"
    if resume and record.is_file() and (folder / "config.json").is_file():
        return json.loads(record.read_text())
    cfg = load_config(source)
    save_checkpoint(folder, cfg, load_state_dict(source), (source / "README.md").read_text())
    info = {"from": str(source), "steps": cfg.provenance.get("steps"), "reused": True}
    (out / "train.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


def finetune_stage(p: Profile, out: Path, resume: bool) -> dict[str, Any]:
    """``p.finetune_steps`` more steps from the trained policy with JPEG artefacts in half the
    frames (``geco finetune --from … --warm-fraction 0 --image-shift S --image-jpeg LO,HI``)."""
    train = TrainConfig(
        steps=p.finetune_steps,
        batch_size=p.batch_size,
        lr=p.finetune_lr,
        warmup_steps=min(100, p.warmup_steps),
        save_every=500,
        progress=False,
    )
    base = out / "checkpoints" / "camera"
    job = TrainJob(
        load_config(base), train, out / "data" / "train", out / "checkpoints" / "tuned",
        shift=p.image_shift, jpeg=p.jpeg_augment, init=base,
    )  # fmt: skip
    dataset = EpisodeDataset(out / "data" / "train")
    return _run_job(p, job, out / "finetune.json", resume, len(job.rows(dataset)), len(dataset))


@dataclass(frozen=True)
class TrainJob:
    """One training run, as every DDP rank repeats it."""

    cfg: GeCOConfig
    train: TrainConfig
    data: Path
    folder: Path
    shift: int = 0
    jpeg: tuple[int, int] | None = None
    init: Path | None = None  # fine-tune this checkpoint (geco.finetune) instead of training
    resume: bool = False

    def rows(self, dataset: EpisodeDataset) -> RenderedSteps:
        return RenderedSteps(dataset, shift=self.shift, jpeg=self.jpeg)

    def run(self) -> None:
        rows = self.rows(EpisodeDataset(self.data))
        if self.init is None:
            Trainer(self.cfg, self.train, rows, self.folder).run(resume=self.resume)
        else:
            finetune(self.init, rows, self.folder, self.train, resume=self.resume, warm_fraction=0)


def _run_job(
    p: Profile, job: TrainJob, record: Path, resume: bool, rows: int, steps: int
) -> dict[str, Any]:
    """Run ``job`` on ``p.ranks`` processes (continuing a stopped run with ``resume``), or
    reuse a finished one; its figures are kept in ``record``."""
    state = job.folder / "train_state" / "state.json"
    done = json.loads(state.read_text())["step"] if state.is_file() else 0
    if resume and done >= job.train.steps and record.is_file():
        return json.loads(record.read_text())
    job = replace(job, resume=resume and state.is_file())
    started = time.perf_counter()
    if p.ranks == 1:
        torch.set_num_threads(1)
        job.run()
    else:
        _train_ranks(p.ranks, job)
    seconds = time.perf_counter() - started
    info = {
        "steps": job.train.steps,
        "steps_this_run": job.train.steps - done,
        "seconds": round(seconds, 1),
        "ms_per_step": round(1000 * seconds / max(job.train.steps - done, 1), 1),
        "ranks": p.ranks,
        "rows": rows,
        "dataset_steps": steps,
    }
    record.write_text(json.dumps(info, indent=2) + "\n")
    return info


def _train_ranks(ranks: int, job: TrainJob) -> None:
    """DDP (gloo) over ``ranks`` local processes, as ``torchrun --standalone`` would run it."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_train_rank, args=(r, ranks, port, job)) for r in range(ranks)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join()
    failed = [r for r, proc in enumerate(procs) if proc.exitcode != 0]
    if failed:
        raise RuntimeError(f"training ranks {failed} failed")


def _train_rank(rank: int, world: int, port: int, job: TrainJob) -> None:
    env = {"RANK": rank, "LOCAL_RANK": rank, "WORLD_SIZE": world, "MASTER_PORT": port}
    os.environ.update({k: str(v) for k, v in env.items()} | {"MASTER_ADDR": "127.0.0.1"})
    torch.set_num_threads(1)
    job.run()
    torch.distributed.destroy_process_group()


#: The policies evaluated: the trained one, and the one fine-tuned with JPEG artefacts.
POLICIES = {"camera": "camera", "tuned": "tuned"}  # evaluation prefix → checkpoints/<folder>


def unknown_prompt_stage(out: Path) -> str:
    """The fine-tuned policy's unknown instructions get their own untrained embedding row, as
    the state policy's do (issue 15, ``convert_unknown_prompt.py``); known prompts act
    bit-identically, so no evaluation changes."""
    folder = out / "checkpoints" / "tuned"
    cfg = load_config(folder)
    if cfg.encoder.unknown_prompt == "separate":
        return "kept"
    cfg, state = to_separate_unknown(cfg, load_state_dict(folder))
    cfg = replace_config(cfg, provenance={**cfg.provenance, "unknown_prompt": "separate"})
    save_checkpoint(folder, cfg, state, (folder / "README.md").read_text())
    return "added"


def calibrate_stage(p: Profile, out: Path, resume: bool) -> dict[str, Any]:
    """The served OOD thresholds (``geco calibrate``) from the rendered steps of held-out
    demonstrations, written into each policy's checkpoint (before ``ood_stage`` serves the
    contrast score in the fine-tuned one: so a resumed run reuses them)."""
    record = out / "calibrate.json"
    if resume and record.is_file():
        return json.loads(record.read_text())
    collected = collect_stage(p, out, resume, "calibration", p.calibration_demos, CALIBRATION_SEED)
    rows = RenderedSteps(EpisodeDataset(collected["output"]))
    thresholds = {
        name: calibrate_checkpoint(out / "checkpoints" / folder, rows, quantile=0.9)
        for name, folder in POLICIES.items()
    }
    record.write_text(json.dumps(thresholds, indent=2) + "\n")
    return thresholds


def ood_stage(p: Profile, out: Path, resume: bool) -> dict[str, Any]:
    """The bundled policy's served OOD calibration (``geco ood --write`` on
    ``checkpoints/tuned``: the contrast score, its thresholds and the episode test, from
    warm-started episodes), and how it does under the task, lighting and sensor shifts."""
    record = out / "ood" / "ood-shifts.json"
    if resume and record.is_file():
        return json.loads(record.read_text())
    settings = ShiftSettings(
        id_tasks=p.tasks,
        ood_tasks=tuple(HELD_OUT) if p.tasks == tuple(MT10) else ("faucet-open-v3", "hammer-v3"),
        shifts=p.ood_shifts,
        calibration_episodes=p.ood_calibration,
        episodes=p.ood_episodes,
        ood_episodes=p.ood_task_episodes,
        shift_episodes=p.ood_shift_episodes,
        episode_steps=p.episode_steps,
        batch=p.batch,
        workers=p.workers,
        progress=False,
    )
    folder = out / "checkpoints" / "tuned"
    started = time.perf_counter()
    report = run_shift_benchmark(str(folder), None, settings)
    report["wall_seconds"] = round(time.perf_counter() - started, 1)
    write_served(folder, report)
    write_report(out / "ood", report)
    return report


def eval_stage(p: Profile, out: Path, resume: bool) -> dict[str, dict[str, Any]]:
    """Each camera policy raw and at each JPEG quality, and the state policy, same layouts."""
    runs: dict[str, tuple[Path, int | None, str]] = {}
    for name, folder in POLICIES.items():
        camera = out / "checkpoints" / folder
        runs[f"{name}-raw"] = (camera, None, "4:2:0")
        runs |= {f"{name}-jpeg{q}": (camera, q, "4:2:0") for q in p.qualities}
        runs |= {f"{name}-jpeg{q}-444": (camera, q, "4:4:4") for q in p.full_chroma}
    runs["state"] = (STATE_MODEL, None, "4:2:0")
    summaries: dict[str, dict[str, Any]] = {}
    pool = EvalPool(p.workers) if p.workers > 1 else None
    try:
        for name, (checkpoint, quality, subsampling) in runs.items():
            cached = out / "evals" / name / "eval.json"
            if resume and cached.is_file():
                payload = json.loads(cached.read_text())
                payload.pop("episodes")
                summaries[name] = payload
                continue
            settings = EvalSettings(
                tasks=p.tasks,
                episodes=p.episodes,
                episode_steps=p.episode_steps,
                batch=p.batch,
                workers=p.workers,
                progress=False,
                jpeg_quality=quality,
                jpeg_subsampling=subsampling,
            )
            summary, results = evaluate(PlannerSpec(str(checkpoint)), settings, name, pool)
            write_eval(out / "evals" / name, summary, results)
            summaries[name] = summary
            print(f"{name}: success {summary['mean']['success']:.3f}, "
                  f"NFE {summary['mean']['mean_nfe']:.2f}", flush=True)  # fmt: skip
    finally:
        if pool is not None:
            pool.close()
    return summaries


def bundle(p: Profile, out: Path, report: dict[str, Any], target: Path) -> str:
    """Copy the checkpoint to ``target`` with its model card, if it reaches
    :data:`BUNDLE_SUCCESS` on raw frames; returns what it did."""
    success = report["evals"]["tuned-raw"]["mean"]["success"]
    if success < BUNDLE_SUCCESS:
        return f"not bundled: mean success {success:.3f} < {BUNDLE_SUCCESS}"
    source = out / "checkpoints" / "tuned"
    provenance = dict(load_config(source).provenance)
    data = Path(str(provenance.get("data", "")))
    if data.is_absolute() and data.is_relative_to(ROOT):
        provenance["data"] = str(data.relative_to(ROOT))
    provenance["command"] = report["command"]
    cfg = replace_config(load_config(source), provenance=provenance)
    save_checkpoint(target, cfg, load_state_dict(source), model_card_text(p, cfg, report))
    return f"bundled as {target} (mean success {success:.3f})"


def model_card_text(p: Profile, cfg: GeCOConfig, report: dict[str, Any]) -> str:
    evals = report["evals"]
    raw, jpeg = evals["tuned-raw"], evals.get(f"tuned-jpeg{DEFAULT_QUALITY}")
    trained = evals.get("camera-raw")
    rows = [f"| {t} | {raw['per_task'][t]['success']:.2f} | "
            f"{raw['per_task'][t]['mean_nfe']:.2f} | "
            f"{evals['state']['per_task'][t]['success']:.2f} |" for t in p.tasks]  # fmt: skip
    image = f"observation/images/{p.camera}"
    lines = [
        f"# {cfg.name} (version {cfg.version})",
        "",
        "A GeCO policy for the ten Meta-World MT10 tasks that sees the scene through **one "
        f"camera** (`{p.camera}`, {p.image_size} × {p.image_size}) and the robot's "
        "**proprioception** only — no object or goal positions. Built by "
        "`benchmarks/metaworld/camera.py` (see `benchmarks/metaworld/CAMERA.md`).",
        "",
        "## Inputs",
        "",
        "- `observation/state`: float32 [4] — hand xyz and gripper opening (the first four "
        "entries of Meta-World's 39-D observation)",
        f"- `{image}`: uint8 [{p.image_size}, {p.image_size}, 3] — Meta-World's "
        f"`{p.camera}` camera rendered offscreen **without shadows or reflections** "
        "(`geco_client.sim.camera.render`; the frames it was trained on), raw or as JPEG/PNG bytes",
        "- `prompt`: one of the ten MT10 instructions",
        "",
        "## Outputs",
        "",
        f"- `actions`: float32 [{cfg.action.horizon}, {cfg.action.dim}] in robot units; "
        f"execute {cfg.action.steps_per_call} before replanning",
        "",
        "## Sampler defaults and OOD",
        "",
        f"- K_max {cfg.sampler.max_steps}, τ {cfg.sampler.tolerance}",
        *_ood_card_lines(p, report),
        "",
        "## Evaluation",
        "",
        f"{p.episodes} episodes per task on the Table 1 layouts (seed 0), at most "
        f"{p.episode_steps} steps, a frame rendered at each planning call:",
        "",
        "| task | success | mean NFE | state policy (same layouts) |",
        "|---|---:|---:|---:|",
        *rows,
        f"| **mean** | **{raw['mean']['success']:.3f}** | {raw['mean']['mean_nfe']:.2f} | "
        f"{evals['state']['mean']['success']:.3f} |",
        "",
    ]
    full = evals.get(f"tuned-jpeg{DEFAULT_QUALITY}-444")
    if jpeg is not None:
        lines += [f"Through JPEG at quality {DEFAULT_QUALITY} (geco_client's default, 4:2:0 "
                  f"chroma): success {jpeg['mean']['success']:.3f}"
                  + (f"; without chroma subsampling (4:4:4): {full['mean']['success']:.3f}"
                     if full is not None else "")
                  + f" ({_flips(report, f'tuned-jpeg{DEFAULT_QUALITY}')} against raw "
                  "frames); PNG is lossless, so it keeps the raw rate. "
                  "`benchmarks/metaworld/CAMERA.md` has the other qualities and the OOD score "
                  "under a lighting shift.", ""]  # fmt: skip
    if trained is not None:
        lines += [f"Training: {p.steps} steps, then {p.finetune_steps} steps with half the "
                  f"frames through JPEG at a quality drawn from {list(p.jpeg_augment)} "
                  f"(`geco train/finetune --image-jpeg`); before that fine-tune it reached "
                  f"{trained['mean']['success']:.3f} on raw frames "
                  f"({_flips(report, 'tuned-raw')} for the fine-tuned one).", ""]  # fmt: skip
    lines += [
        "## The robot side",
        "",
        "A robot sends the 4-D proprioceptive state and the frame it renders at each planning "
        "call. In MuJoCo, `geco-robot URL --model " + cfg.name + " [--image-encoding jpeg]` "
        "and `geco eval --server URL` build exactly that from the served metadata "
        "(`geco_client.sim.views`), rendering only at planning calls.",
        *_warm_card_lines(p, report),
        "",
        "## Rebuild",
        "",
        "```bash",
        "python benchmarks/metaworld/camera.py --md benchmarks/metaworld/CAMERA.md --bundle",
        "```",
        "",
        "## Provenance",
        "",
        *[f"- {k}: {v}" for k, v in sorted(cfg.provenance.items())],
    ]
    return "\n".join(lines) + "\n"


def _warm_card_lines(p: Profile, report: dict[str, Any]) -> list[str]:
    """How warm-started replanning (what the OOD calibration ran) compares with the cold
    evaluation on the same layouts."""
    ood = report.get("ood")
    cold = report.get("cold_on_ood_layouts")
    if ood is None or cold is None:
        return []
    warm = ood["success"]["none"]
    line = (f"Warm-started replanning (`--warm-start`), which the OOD calibration ran, reached "
            f"{warm:.3f} on the first {p.ood_episodes} layouts per task, against {cold:.3f} "
            "replanning cold on the same layouts")  # fmt: skip
    if warm < cold:
        line += ("; this field was not fine-tuned for warm starts (issue 14's "
                 "`--warm-fraction`), so replan cold for the success above, knowing the "
                 "episode test's false-alarm rate was calibrated warm")  # fmt: skip
    return ["", line + "."]


def _ood_card_lines(p: Profile, report: dict[str, Any]) -> list[str]:
    """What the served OOD score and episode test catch (``ood_stage``), for the card."""
    ood = report.get("ood")
    if ood is None:
        return []
    test, auroc = ood["per_episode"]["episode test (contrast)"], ood["per_call_auroc"]["contrast"]
    shifts = [s for s in p.ood_shifts if s in test]
    caught = ", ".join(f"{s} {100 * test[s]['stopped']:.0f} %" for s in shifts)
    return [
        f"- OOD: the contrast score and the episode test (`geco ood --write`, calibrated on "
        f"{p.ood_calibration} warm-started episodes per task, unknown instructions on their own "
        f"untrained embedding row); in testing it stopped {100 * test['none']['stopped']:.1f} % "
        f"of ID episodes and, by shift, {caught}; per-call AUROC "
        + ", ".join(f"{s} {auroc[s]:.3f}" for s in shifts)
        + " (`benchmarks/metaworld/CAMERA.md`).",
    ]


def cold_success(folder: Path, episodes: int) -> float:
    """The success of an evaluation's first ``episodes`` layouts per task (the OOD test's)."""
    rows = json.loads((folder / "eval.json").read_text())["episodes"]
    first = set(sorted({r["seed"] for r in rows})[:episodes])
    chosen = [r["success"] for r in rows if r["seed"] in first]
    return round(sum(chosen) / len(chosen), 4)


def paired(out: Path, pairs: dict[str, str]) -> dict[str, dict[str, float]]:
    """Each evaluation (a key of ``pairs``) against its reference (the value) on the same
    episodes: successes lost and gained, and McNemar's exact two-sided p-value."""

    def outcomes(name: str) -> dict[tuple[str, int], bool]:
        payload = json.loads((out / "evals" / name / "eval.json").read_text())
        return {(e["task"], e["seed"]): bool(e["success"]) for e in payload["episodes"]}

    table: dict[str, dict[str, float]] = {}
    for name, reference in pairs.items():
        raw, other = outcomes(reference), outcomes(name)
        lost = sum(raw[k] and not other[k] for k in raw)
        gained = sum(other[k] and not raw[k] for k in raw)
        n, k = lost + gained, min(lost, gained)
        p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0
        table[name] = {"lost": lost, "gained": gained, "p": round(p, 3), "against": reference}
    return table


def comparisons(names: list[str]) -> dict[str, str]:
    """What each evaluation is compared with: a JPEG one with its policy's raw frames, the
    fine-tuned policy's raw frames with the trained policy's."""
    pairs = {n: f"{n.partition('-')[0]}-raw" for n in names if "-jpeg" in n}
    if "tuned-raw" in names and "camera-raw" in names:
        pairs["tuned-raw"] = "camera-raw"
    return pairs


def _flips(report: dict[str, Any], name: str) -> str:
    f = report["paired"].get(name)
    if f is None:
        return "no paired comparison"
    return f"{f['lost']} episodes lost, {f['gained']} gained, McNemar p = {f['p']}"


def markdown(p: Profile, report: dict[str, Any]) -> str:
    evals = report["evals"]
    names = list(evals)
    lines = [
        "# Meta-World MT10 from one camera",
        "",
        f"Command: `{report['command']}`",
        "",
        f"Observation: the `{p.camera}` camera at {p.image_size}×{p.image_size} (rendered "
        f"without shadows or reflections, `geco.sim.camera`), proprioception (hand xyz + "
        f"gripper: the first 4 entries of the 39-D state, no object or goal) and the prompt. "
        f"{p.demos} expert demonstrations per task, the frame rendered before every "
        f"{p.render_every}th action only; training starts chunks at rendered frames only "
        f"(`geco.sim.frames.RenderedSteps`, random shift ±{p.image_shift} px). GeCO α 0.8, "
        f"MLP {p.hidden_dim}×{p.depth}, CNN {list(p.channels)}, {p.steps} steps at batch "
        f"{p.batch_size} on {p.ranks} DDP processes of one thread. Evaluation: {p.episodes} "
        f"episodes per task on the Table 1 layouts (seed 0), at most {p.episode_steps} "
        f"steps, K_max {p.max_steps}, τ {p.tolerance}, a frame rendered at each planning "
        f"call only; the state policy is `models/geco-metaworld-mt10` on the same layouts.",
        "",
        "| task | " + " | ".join(names) + " |",
        "|---|" + "---:|" * len(names),
    ]
    for task in p.tasks:
        cells = [
            f"{evals[n]['per_task'][task]['success']:.2f} "
            f"({evals[n]['per_task'][task]['mean_nfe']:.2f})"
            for n in names
        ]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    means = [f"**{evals[n]['mean']['success']:.3f}** ({evals[n]['mean']['mean_nfe']:.2f})"
             for n in names]  # fmt: skip
    lines += ["| **mean** | " + " | ".join(means) + " |"]
    flips = [f"{report['paired'][n]['lost']} / {report['paired'][n]['gained']} "
             f"(p {report['paired'][n]['p']})" if n in report["paired"] else ""
             for n in names]  # fmt: skip
    lines += ["| episodes lost / gained | " + " | ".join(flips) + " |", ""]
    lines += [
        "Cells: success (mean NFE per planning call). `camera-…`: the policy after training; "
        f"`tuned-…`: after {p.finetune_steps} more steps (lr {p.finetune_lr:g}) with half the "
        f"training frames through JPEG at a quality drawn from {list(p.jpeg_augment)} — "
        "the bundled one. `…-jpegQ`: every frame through JPEG at quality Q (simplejpeg, "
        "4:2:0: the client's encoder and the server's decoder) before the policy sees it, "
        f'as a robot sending `image_encoding="jpeg"` does; the shipped default quality is '
        f"{DEFAULT_QUALITY}. Lost / gained: episodes against the same policy's raw frames "
        "(for `tuned-raw`: against `camera-raw`), with McNemar's exact p.",
        "",
        "## OOD, as the bundled policy serves it",
        "",
        f"`geco ood --write` on the fine-tuned policy: the contrast score, its per-call "
        f"thresholds and the episode test calibrated on {p.ood_calibration} warm-started "
        f"episodes per task, then tested on {p.ood_episodes} ID episodes per task and the "
        f"shifts {', '.join(p.ood_shifts)} (a lighting shift only a camera sees; the sensor "
        "shift moves object 1's position in a state the camera policy does not read).",
        "",
        report["ood_page"].strip(),
        "",
        "## Timings",
        "",
        "| stage | |",
        "|---|---|",
    ]
    for stage, info in report["timings"].items():
        lines.append(f"| {stage} | {info} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="every stage at a tiny scale")
    parser.add_argument("--out", type=Path, default=None, help="run folder (runs/camera-…)")
    parser.add_argument("--resume", action="store_true", help="reuse finished stages in --out")
    parser.add_argument("--md", type=Path, default=None, help="write the report page here")
    parser.add_argument("--steps", type=int, default=None, help="training steps override")
    parser.add_argument("--episodes", type=int, default=None, help="evaluation episodes/task")
    parser.add_argument(
        "--qualities", default=None, metavar="Q1,Q2,…",
        help="JPEG qualities to evaluate (default: the profile's)",
    )  # fmt: skip
    parser.add_argument(
        "--trained", type=Path, default=None,
        help="a trained camera checkpoint to use as the train stage's result (skips training)",
    )  # fmt: skip
    parser.add_argument(
        "--bundle", action="store_true",
        help=f"write {BUNDLE.relative_to(ROOT)} if the policy reaches {BUNDLE_SUCCESS}",
    )  # fmt: skip
    args = parser.parse_args(argv)
    p = QUICK if args.quick else FULL
    if args.steps is not None:
        p = replace(p, steps=args.steps)
    if args.episodes is not None:
        p = replace(p, episodes=args.episodes)
    if args.qualities is not None:
        p = replace(p, qualities=tuple(int(q) for q in args.qualities.split(",") if q.strip()))
    out = args.out or ROOT / "runs" / ("camera-quick" if args.quick else "camera-full")
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, str] = {}
    started = time.perf_counter()
    collected = collect_stage(p, out, args.resume)
    timings["collect"] = _timing(collected, started)
    print(f"collect: {timings['collect']}", flush=True)
    if args.trained is not None:
        trained = use_trained(out, args.trained, args.resume)
        timings["train"] = f"reused: {args.trained} ({trained['steps']} steps)"
    else:
        trained = train_stage(p, out, args.resume)
        timings["train"] = _train_timing(trained)
    print(f"train: {timings['train']}", flush=True)
    tuned = finetune_stage(p, out, args.resume)
    timings["fine-tune with JPEG"] = _train_timing(tuned)
    print(f"fine-tune: {timings['fine-tune with JPEG']}", flush=True)
    print(f"unknown-prompt row: {unknown_prompt_stage(out)}", flush=True)
    started = time.perf_counter()
    calibrated = calibrate_stage(p, out, args.resume)
    timings["calibrate"] = f"{time.perf_counter() - started:.0f} s (reused or not)"
    ood = ood_stage(p, out, args.resume)
    timings["OOD calibration"] = f"{ood.get('wall_seconds', 0):.0f} s (reused or not)"
    started = time.perf_counter()
    evals = eval_stage(p, out, args.resume)
    walls = [s["mean"]["wall_seconds"] for s in evals.values()]
    timings["evaluate"] = f"{sum(walls):.0f} s in {len(evals)} evaluations (reused or not)"
    command = "python benchmarks/metaworld/camera.py " + shlex.join(sys.argv[1:])
    report = {
        "command": command.strip(),
        "profile": asdict(p),
        "collect": collected,
        "train": trained,
        "finetune": tuned,
        "calibration": calibrated,
        "ood": {k: ood[k] for k in ("per_call_auroc", "per_episode", "success")},
        "ood_page": ood_markdown(ood),
        "timings": timings,
        "evals": {n: {"per_task": s["per_task"], "mean": s["mean"]} for n, s in evals.items()},
        "paired": paired(out, comparisons(list(evals))),
        "cold_on_ood_layouts": cold_success(out / "evals" / "tuned-raw", p.ood_episodes),
    }
    (out / "results.json").write_text(json.dumps(report, indent=2) + "\n")
    page = markdown(p, report)
    if args.md is not None:
        kept = args.md.read_text().partition(NOTES)[2] if args.md.is_file() else ""
        args.md.write_text(page + (f"\n{NOTES}{kept}" if kept else ""))
    print(page, end="")
    if args.bundle:
        print(bundle(p, out, report, BUNDLE))
    return 0


def _train_timing(info: dict[str, Any]) -> str:
    return (
        f"{info['seconds']:.0f} s for {info['steps_this_run']} steps "
        f"({info['ms_per_step']:.0f} ms/step, {info['ranks']} DDP ranks × 1 thread; "
        f"{info['rows']} rendered rows of {info['dataset_steps']} steps)"
    )


def _timing(collected: dict[str, Any], started: float) -> str:
    if "seconds" not in collected:
        return "reused"
    return (
        f"{collected['seconds']:.0f} s ({collected['episodes']} demos, "
        f"{collected['steps_simulated']} env steps{', reused' if collected.get('reused') else ''})"
    )


if __name__ == "__main__":
    sys.exit(main())
