"""A camera policy for Meta-World MT10: one rendered camera + proprioception + the prompt.

collect (expert demos, the camera rendered before every 4th action, the state cut to hand xyz
+ gripper) → train (GeCO α=0.8, the MLP field over a small CNN's token, chunks starting at
rendered frames only, two DDP processes of one thread) → fine-tune with JPEG artefacts (half
the frames through a JPEG round trip at a random quality, so that a robot sending JPEG costs
nothing) → calibrate the OOD threshold → evaluate on the Table 1 layouts (frames rendered at
planning calls only), each policy raw and through JPEG, beside the bundled state policy on the
same layouts → ``CAMERA.md`` and ``results.json``. The fine-tuned policy is the one bundled.

Usage: ``python -m benchmarks.metaworld.camera [--quick] [--out DIR] [--resume] [--md PATH]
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
from geco.commands.reports import shift_markdown, write_eval, write_shift_detection  # noqa: E402
from geco.config import EncoderConfig, GeCOConfig, MLPConfig, SamplerConfig  # noqa: E402
from geco.config import replace as replace_config  # noqa: E402
from geco.data import EpisodeDataset  # noqa: E402
from geco.encoders import to_separate_unknown  # noqa: E402
from geco.finetune import finetune  # noqa: E402
from geco.recipe import config_for_dataset  # noqa: E402
from geco.sim.collect import collect  # noqa: E402
from geco.sim.envs import HELD_OUT, MT10  # noqa: E402
from geco.sim.evaluate import EvalPool, evaluate  # noqa: E402
from geco.sim.frames import RenderedSteps  # noqa: E402
from geco.sim.planner import PlannerSpec  # noqa: E402
from geco.sim.rollout import EvalSettings  # noqa: E402
from geco.sim.served_calibration import write_served  # noqa: E402
from geco.sim.shift_detection import ShiftSettings, run_shift_detection  # noqa: E402
from geco.training import TrainConfig, Trainer  # noqa: E402
from recipes.camera_profiles import DEFAULT_QUALITY, FULL, QUICK, Profile  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
STATE_MODEL = ROOT / "models" / "geco-metaworld-mt10"
#: ``--md``: what follows this line in an existing page (hand-written findings) is kept.
NOTES = "<!-- notes: kept when the page is rewritten -->"
CALIBRATION_SEED = 500_000  # demonstration layouts disjoint from training's (seeds 0, 1, …)


@dataclass(frozen=True)
class TrainRecord:
    """A training (or fine-tuning) run's figures, as ``train.json`` or ``finetune.json`` keep."""

    steps: int
    steps_this_run: int
    seconds: float
    ms_per_step: float
    ranks: int
    rows: int
    dataset_steps: int

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class TrainedFrom:
    """The train stage's result when ``--trained`` gave the checkpoint: where from, its steps."""

    source: str
    steps: int | None
    reused: bool = True

    def to_json(self) -> dict[str, Any]:
        return {"from": self.source, "steps": self.steps, "reused": self.reused}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainedFrom:
        return cls(source=d["from"], steps=d["steps"], reused=d["reused"])


@dataclass(frozen=True)
class Flips:
    """One evaluation against its reference on the same episodes: successes lost and gained,
    McNemar's exact two-sided p-value, and the reference's name."""

    lost: int
    gained: int
    p: float
    against: str


@dataclass(frozen=True)
class CameraReport:
    """What ``results.json`` holds (``to_json``). ``collect``, ``calibration``, ``ood`` and
    ``evals`` are the library's own summaries, kept as they come."""

    command: str
    profile: dict[str, Any]
    collect: dict[str, Any]
    train: TrainRecord | TrainedFrom
    finetune: TrainRecord
    calibration: dict[str, Any]
    ood: dict[str, Any]
    ood_page: str
    timings: dict[str, str]
    evals: dict[str, dict[str, Any]]
    paired: dict[str, Flips]
    cold_on_ood_layouts: float

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "train": self.train.to_json()}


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


def train_stage(p: Profile, out: Path, resume: bool) -> TrainRecord:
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


def use_trained(out: Path, source: Path, resume: bool) -> TrainedFrom:
    """``source`` (a trained camera checkpoint) as the train stage's result."""
    folder, record = out / "checkpoints" / "camera", out / "train.json"
    if resume and record.is_file() and (folder / "config.json").is_file():
        return TrainedFrom.from_json(json.loads(record.read_text()))
    cfg = load_config(source)
    save_checkpoint(folder, cfg, load_state_dict(source), (source / "README.md").read_text())
    info = TrainedFrom(source=str(source), steps=cfg.provenance.get("steps"))
    (out / "train.json").write_text(json.dumps(info.to_json(), indent=2) + "\n")
    return info


def finetune_stage(p: Profile, out: Path, resume: bool) -> TrainRecord:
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
) -> TrainRecord:
    """Run ``job`` on ``p.ranks`` processes (continuing a stopped run with ``resume``), or
    reuse a finished one; its figures are kept in ``record``."""
    state = job.folder / "train_state" / "state.json"
    done = json.loads(state.read_text())["step"] if state.is_file() else 0
    if resume and done >= job.train.steps and record.is_file():
        return TrainRecord(**json.loads(record.read_text()))
    job = replace(job, resume=resume and state.is_file())
    started = time.perf_counter()
    if p.ranks == 1:
        torch.set_num_threads(1)
        job.run()
    else:
        _train_ranks(p.ranks, job)
    seconds = time.perf_counter() - started
    info = TrainRecord(
        steps=job.train.steps,
        steps_this_run=job.train.steps - done,
        seconds=round(seconds, 1),
        ms_per_step=round(1000 * seconds / max(job.train.steps - done, 1), 1),
        ranks=p.ranks,
        rows=rows,
        dataset_steps=steps,
    )
    record.write_text(json.dumps(info.to_json(), indent=2) + "\n")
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
    the state policy's do (``recipes/unknown_prompt.py``); known prompts act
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
    shifts = run_shift_detection(PlannerSpec(str(folder)), None, settings)
    report = shifts.to_json()
    report["wall_seconds"] = round(time.perf_counter() - started, 1)
    write_served(folder, shifts.served, shifts.settings)
    write_shift_detection(out / "ood", report)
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


def cold_success(folder: Path, episodes: int) -> float:
    """The success of an evaluation's first ``episodes`` layouts per task (the OOD test's)."""
    rows = json.loads((folder / "eval.json").read_text())["episodes"]
    first = set(sorted({r["seed"] for r in rows})[:episodes])
    chosen = [r["success"] for r in rows if r["seed"] in first]
    return round(sum(chosen) / len(chosen), 4)


def paired(out: Path, pairs: dict[str, str]) -> dict[str, Flips]:
    """Each evaluation (a key of ``pairs``) against its reference (the value) on the same
    episodes: successes lost and gained, and McNemar's exact two-sided p-value."""

    def outcomes(name: str) -> dict[tuple[str, int], bool]:
        payload = json.loads((out / "evals" / name / "eval.json").read_text())
        return {(e["task"], e["seed"]): bool(e["success"]) for e in payload["episodes"]}

    table: dict[str, Flips] = {}
    for name, reference in pairs.items():
        raw, other = outcomes(reference), outcomes(name)
        lost = sum(raw[k] and not other[k] for k in raw)
        gained = sum(other[k] and not raw[k] for k in raw)
        n, k = lost + gained, min(lost, gained)
        p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0
        table[name] = Flips(lost=lost, gained=gained, p=round(p, 3), against=reference)
    return table


def comparisons(names: list[str]) -> dict[str, str]:
    """What each evaluation is compared with: a JPEG one with its policy's raw frames, the
    fine-tuned policy's raw frames with the trained policy's."""
    pairs = {n: f"{n.partition('-')[0]}-raw" for n in names if "-jpeg" in n}
    if "tuned-raw" in names and "camera-raw" in names:
        pairs["tuned-raw"] = "camera-raw"
    return pairs


def markdown(p: Profile, report: CameraReport) -> str:
    evals = report.evals
    names = list(evals)
    lines = [
        "# Meta-World MT10 from one camera",
        "",
        f"Command: `{report.command}`",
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
    flips = [f"{report.paired[n].lost} / {report.paired[n].gained} "
             f"(p {report.paired[n].p})" if n in report.paired else ""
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
        report.ood_page.strip(),
        "",
        "## Timings",
        "",
        "| stage | |",
        "|---|---|",
    ]
    for stage, info in report.timings.items():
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
        timings["train"] = f"reused: {args.trained} ({trained.steps} steps)"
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
    command = "python -m benchmarks.metaworld.camera " + shlex.join(sys.argv[1:])
    report = CameraReport(
        command=command.strip(),
        profile=asdict(p),
        collect=collected,
        train=trained,
        finetune=tuned,
        calibration=calibrated,
        ood={k: ood[k] for k in ("per_call_auroc", "per_episode", "success")},
        ood_page=shift_markdown(ood),
        timings=timings,
        evals={n: {"per_task": s["per_task"], "mean": s["mean"]} for n, s in evals.items()},
        paired=paired(out, comparisons(list(evals))),
        cold_on_ood_layouts=cold_success(out / "evals" / "tuned-raw", p.ood_episodes),
    )
    (out / "results.json").write_text(json.dumps(report.to_json(), indent=2) + "\n")
    page = markdown(p, report)
    if args.md is not None:
        kept = args.md.read_text().partition(NOTES)[2] if args.md.is_file() else ""
        args.md.write_text(page + (f"\n{NOTES}{kept}" if kept else ""))
    print(page, end="")
    return 0


def _train_timing(info: TrainRecord) -> str:
    return (
        f"{info.seconds:.0f} s for {info.steps_this_run} steps "
        f"({info.ms_per_step:.0f} ms/step, {info.ranks} DDP ranks × 1 thread; "
        f"{info.rows} rendered rows of {info.dataset_steps} steps)"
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
