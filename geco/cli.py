"""The ``geco`` command: train, finetune, calibrate, infer, toy-data, collect, eval, ood.

``geco serve`` and ``geco score`` are aliases of the server's ``geco-serve`` and the client's
``geco-score``: the rest of the command line goes to them unchanged.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError

from geco.config import EncoderConfig, ObjectiveConfig
from geco.data import EpisodeDataset
from geco.errors import GeCOError
from geco.recipe import NETWORK_DEFAULTS
from geco_client.errors import ClientError
from geco_client.lerobot.mapping import KeyMapping

if TYPE_CHECKING:
    from geco.training import TrainConfig

#: The console script ``geco serve`` hands its arguments to (the geco_server package's).
SERVE_SCRIPT = "geco-serve"


def _train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data", required=True, help="dataset folder: geco (see geco.data) or LeRobot"
    )
    parser.add_argument("--output", required=True, help="checkpoint folder to write")
    parser.add_argument("--steps", type=int, default=2000, help="optimiser steps (default 2000)")
    parser.add_argument("--batch-size", type=int, default=256, help="global batch (default 256)")
    parser.add_argument("--lr", type=float, default=3e-4, help="peak learning rate")
    parser.add_argument("--warmup-steps", type=int, default=100)
    parser.add_argument("--weight-decay", type=float, default=1e-4)
    parser.add_argument("--ema-decay", type=float, default=0.999)
    parser.add_argument("--grad-clip", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save-every", type=int, default=500, help="checkpoint period in steps")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--resume", action="store_true", help="continue from OUTPUT/train_state")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--scale", type=float, default=4.0, help="λ of c(γ) (default 4)")
    parser.add_argument("--alpha", type=float, default=0.8, help="truncation onset α (default 0.8)")
    parser.add_argument(
        "--warm-fraction", type=float, default=None,
        help="share of each batch trained on warm-start iterates (train: default 0; finetune "
        "of a GeCO checkpoint: default 0.5)",
    )  # fmt: skip
    parser.add_argument(
        "--warm-noise", default=None, metavar="LO,HI",
        help="σ range of the warm iterates' perturbation (default 0.01,0.5)",
    )  # fmt: skip


def _train_config(args: argparse.Namespace) -> TrainConfig:
    from geco.training import TrainConfig

    return TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup_steps=args.warmup_steps,
        weight_decay=args.weight_decay,
        ema_decay=args.ema_decay,
        grad_clip=args.grad_clip,
        seed=args.seed,
        save_every=args.save_every,
        device=args.device,
        progress=not args.no_progress,
    )


def _sim_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tolerance", type=float, default=None, help="τ override")
    parser.add_argument("--seed", type=int, default=0, help="evaluation layout seed offset")
    parser.add_argument("--episode-steps", type=int, default=200, help="episode horizon")
    parser.add_argument("--batch", type=int, default=64, help="envs stepped side by side")
    parser.add_argument("--workers", type=int, default=1, help="evaluation processes")
    parser.add_argument("--out", default=None, help="folder for the JSON, markdown (and PNG)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _row_arguments(parser: argparse.ArgumentParser) -> None:
    """Which steps training samples, and how their camera frames are augmented."""
    parser.add_argument(
        "--chunk-starts", choices=["auto", "all", "rendered"], default="auto",
        help="steps a training chunk may start at: rendered frames only (a dataset collected "
        "with --render-every K), every step, or auto (rendered when the dataset says K > 1)",
    )  # fmt: skip
    parser.add_argument(
        "--image-shift", type=int, default=0,
        help="random-shift augmentation of the images by up to N pixels (geco.sim.frames)",
    )  # fmt: skip
    parser.add_argument(
        "--image-jpeg", type=_qualities, default=None, metavar="LO,HI",
        help="half the training frames through a JPEG round trip at a quality drawn from "
        "[LO, HI], so the policy ignores what a robot sending JPEG adds (e.g. 50,95)",
    )  # fmt: skip


def _lerobot_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "LeRobot datasets",
        "--data may be a LeRobot dataset folder (meta/info.json; v3.0 or v2.1). By default "
        "observation.state → observation/state, observation.images.<cam> → "
        "observation/images/<cam>, action → the actions, the task text → prompt "
        "(see geco_client.lerobot.mapping). These flags change that mapping.",
    )
    group.add_argument(
        "--state-key", action="append", default=None, metavar="KEY",
        help="LeRobot state feature(s) to use (repeat for several; default observation.state)",
    )  # fmt: skip
    group.add_argument("--action-key", default=None, help="LeRobot action feature (action)")
    group.add_argument(
        "--cameras", default=None,
        help="comma list of cameras to use, by key or name (default all; '' for none)",
    )  # fmt: skip
    group.add_argument(
        "--rename", action="append", default=[], metavar="LEROBOT_KEY=KEY",
        help="observation key for a LeRobot key (repeatable), e.g. "
        "observation.images.top=observation/image; 'task=KEY' names the prompt",
    )  # fmt: skip
    group.add_argument("--no-prompt", action="store_true", help="leave the task text out")


def _lerobot_mapping(args: argparse.Namespace) -> KeyMapping | None:
    """The mapping the flags ask for (None: no flag given, the default)."""
    given = args.state_key or args.action_key or args.cameras is not None or args.rename
    if not given and not args.no_prompt:
        return None
    cameras = None
    if args.cameras is not None:
        cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]
    return KeyMapping.from_flags(
        args.state_key, args.action_key, cameras, args.rename, prompt=not args.no_prompt
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="geco", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    train = sub.add_parser("train", help="train a GeCO (or rectified-flow) policy on a dataset")
    _train_arguments(train)
    train.add_argument("--network", choices=sorted(NETWORK_DEFAULTS), default="mlp")
    train.add_argument(
        "--network-config",
        default="{}",
        help="JSON overrides of the network config, e.g. '{\"hidden_dim\": 256}'",
    )
    train.add_argument("--objective", choices=["geco", "rf"], default="geco")
    train.add_argument("--horizon", type=int, default=16, help="T_a, actions per chunk")
    train.add_argument("--steps-per-call", type=int, default=8, help="actions executed per call")
    train.add_argument("--embed-dim", type=int, default=128, help="condition token width E")
    train.add_argument("--prompt-dropout", type=float, default=0.1)
    train.add_argument("--name", default="geco-policy", help="model name in config.json")
    train.add_argument(
        "--image-channels", type=_channels, default=None, metavar="C1,C2,…",
        help="the image encoder's stride-2 conv widths (default 32,64,128); as many layers "
        "as take the frame to 1 × 1 (six for 64 × 64) keep positions through its average pool",
    )  # fmt: skip
    _row_arguments(train)
    _lerobot_arguments(train)

    finetune = sub.add_parser(
        "finetune",
        help="plug-and-play: turn a rectified-flow checkpoint into a GeCO field; or train a "
        "GeCO checkpoint on warm-start iterates too (--warm-fraction)",
    )
    finetune.add_argument(
        "--from", dest="source", required=True, help="rectified-flow or GeCO checkpoint"
    )
    _train_arguments(finetune)
    _row_arguments(finetune)

    calibrate = sub.add_parser(
        "calibrate", help="set OOD thresholds from held-out in-distribution episodes"
    )
    calibrate.add_argument("checkpoint")
    calibrate.add_argument("--data", required=True, help="held-out in-distribution dataset")
    calibrate.add_argument("--quantile", type=float, default=0.9, help="ID quantile (default 0.9)")
    calibrate.add_argument("--max-calls", type=int, default=512)
    calibrate.add_argument("--seed", type=int, default=0)

    infer = sub.add_parser("infer", help="plan on observations drawn from a dataset and report")
    infer.add_argument("checkpoint")
    infer.add_argument("--data", required=True, help="dataset to draw observations from")
    infer.add_argument("--calls", type=int, default=16)
    infer.add_argument("--max-steps", type=int, default=None, help="K_max override")
    infer.add_argument("--tolerance", type=float, default=None, help="τ override")
    infer.add_argument("--seed", type=int, default=0)

    sub.add_parser(
        "serve",
        help="serve the checkpoints of a model repository: HTTP + WebSocket on 8000, gRPC on "
        f"8001 (the {SERVE_SCRIPT} command; see {SERVE_SCRIPT} --help)",
        add_help=False,
    )

    collect = sub.add_parser(
        "collect", help="Meta-World expert demonstrations with fresh layouts (successes only)"
    )
    collect.add_argument("--output", required=True, help="dataset folder to write")
    collect.add_argument("--tasks", default="mt10", help="mt10, held-out or a comma list")
    collect.add_argument("--episodes", type=int, default=50, help="successful demos per task")
    collect.add_argument("--seed", type=int, default=0, help="first layout seed (default 0)")
    collect.add_argument("--workers", type=int, default=1, help="collection processes")
    collect.add_argument("--max-steps", type=int, default=500, help="steps per attempt")
    collect.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    collect.add_argument(
        "--format", choices=["geco", "lerobot"], default="geco",
        help="geco (see geco.data) or a LeRobot v3.0 dataset (needs geco-serve[lerobot])",
    )  # fmt: skip
    collect.add_argument(
        "--cameras", default="",
        help="comma list of Meta-World cameras to render each step (corner, topview, …)",
    )  # fmt: skip
    collect.add_argument("--image-size", type=int, default=64, help="rendered pixels, square")
    collect.add_argument(
        "--render-every", type=int, default=1,
        help="render the frame before every K-th action only (held in between; training "
        "then starts chunks at rendered steps only, see geco.sim.frames)",
    )  # fmt: skip
    collect.add_argument(
        "--proprio", action="store_true",
        help="the state is proprioception only: hand xyz + gripper (no object or goal)",
    )  # fmt: skip

    evaluate = sub.add_parser(
        "eval", help="closed-loop Meta-World evaluation of a checkpoint or a policy server"
    )
    evaluate.add_argument("checkpoint", nargs="?", default=None, help="checkpoint folder")
    evaluate.add_argument(
        "--server", default=None, help="evaluate a policy server instead (ws://, grpc://, http://)"
    )
    _sim_arguments(evaluate)
    evaluate.add_argument("--tasks", default="mt10", help="mt10, held-out or a comma list")
    evaluate.add_argument("--episodes", type=int, default=10, help="episodes per task")
    evaluate.add_argument("--max-steps", type=int, default=None, help="K_max (rf: Euler steps)")
    evaluate.add_argument(
        "--jpeg-quality", type=int, default=None,
        help="camera policies: JPEG-encode and decode each frame at this quality first",
    )  # fmt: skip

    sub.add_parser(
        "score",
        help="batch offline scoring of a recorded file on a server (see geco-score --help)",
        add_help=False,
    )
    ood = sub.add_parser(
        "ood",
        help="the OOD benchmark: per call and per episode, over task, layout, sensor and "
        "instruction shifts (--per-call: the paper's §4.3 per-call experiment)",
    )
    ood.add_argument("checkpoint", help="GeCO checkpoint folder")
    _sim_arguments(ood)
    ood.add_argument("--baseline", default=None, help="rectified-flow checkpoint (FM-loss score)")
    ood.add_argument("--id-tasks", default="mt10")
    ood.add_argument("--ood-tasks", default="held-out")
    ood.add_argument("--episodes", type=int, default=20, help="ID test episodes per task")
    ood.add_argument(
        "--calibration-episodes", type=int, default=None,
        help="ID calibration episodes per task (default 30; --per-call: 10)",
    )  # fmt: skip
    ood.add_argument("--ood-episodes", type=int, default=20, help="per held-out task")
    ood.add_argument(
        "--shifts", default="task,layout,sensor,instruction",
        help="comma list of task, layout, sensor, instruction (geco.sim.shifts)",
    )  # fmt: skip
    ood.add_argument("--shift-episodes", type=int, default=10, help="per MT10 task and shift")
    ood.add_argument("--budget", type=float, default=0.05, help="per-episode false-alarm budget")
    ood.add_argument("--drift", type=float, default=0.5, help="the episode test's CUSUM k")
    ood.add_argument(
        "--quick", action="store_true",
        help="a smoke run of every shift kind: 2 tasks, 2 held-out tasks, 2 episodes each",
    )  # fmt: skip
    ood.add_argument(
        "--write", action="store_true",
        help="serve the calibration: the contrast score, its per-call thresholds and the "
        "episode test go into the checkpoint's config.json",
    )  # fmt: skip
    ood.add_argument("--per-call", action="store_true", help="the §4.3 per-call experiment")
    ood.add_argument("--max-steps", type=int, default=10, help="--per-call: K_max (default 10)")
    ood.add_argument("--calls-per-episode", type=int, default=20, help="--per-call: J")
    ood.add_argument("--quantile", type=float, default=0.9, help="ID calibration quantile")
    ood.add_argument(
        "--write-thresholds", action="store_true",
        help="--per-call: store its thresholds in the checkpoints",
    )  # fmt: skip

    toy = sub.add_parser("toy-data", help="write the toy multimodal dataset (for demos, tests)")
    toy.add_argument("--output", required=True)
    toy.add_argument("--episodes-per-label", type=int, default=64)
    toy.add_argument("--prompt", action="store_true", help="add a prompt feature")
    toy.add_argument("--image", action="store_true", help="add a 16x16 image feature")
    toy.add_argument("--seed", type=int, default=0)
    return parser


def _run_train(args: argparse.Namespace) -> None:
    from geco.recipe import config_for_dataset
    from geco.training import Trainer

    dataset = EpisodeDataset(args.data, _lerobot_mapping(args))
    warm: dict[str, Any] = {"warm_fraction": args.warm_fraction or 0.0}
    if args.warm_noise is not None:
        warm["warm_noise"] = _warm_noise(args.warm_noise)
    objective = ObjectiveConfig(kind=args.objective, scale=args.scale, alpha=args.alpha, **warm)
    try:
        overrides = json.loads(args.network_config)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--network-config is not valid JSON ({exc})") from exc
    if not isinstance(overrides, dict):
        raise ValueError("--network-config must be a JSON object")
    # An explicit time_conditioning override is validated against the objective by the config.
    fields = {"time_conditioning": args.objective == "rf"} | overrides
    network = NETWORK_DEFAULTS[args.network].model_validate(fields)
    cfg = config_for_dataset(
        dataset,
        network=network,
        objective=objective,
        encoder=EncoderConfig(
            embed_dim=args.embed_dim,
            prompt_dropout=args.prompt_dropout,
            **({"image_channels": args.image_channels} if args.image_channels else {}),
        ),
        horizon=args.horizon,
        steps_per_call=args.steps_per_call,
        name=args.name,
    )
    rows = _training_rows(dataset, args)
    out = Trainer(cfg, _train_config(args), rows, args.output).run(resume=args.resume)
    print(f"checkpoint written to {out}")


def _channels(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(c) for c in text.split(",") if c.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated widths, got {text!r}") from exc


def _qualities(text: str) -> tuple[int, int]:
    try:
        low, high = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two qualities LO,HI, got {text!r}") from None
    return low, high


def _training_rows(dataset: EpisodeDataset, args: argparse.Namespace) -> EpisodeDataset:
    """The rows training samples: every step, or the rendered ones (``--chunk-starts``),
    their frames augmented as ``--image-shift`` and ``--image-jpeg`` ask."""
    from geco.sim.frames import RenderedSteps, rendered_every

    every = rendered_every(dataset)
    augment = {"shift": args.image_shift, "jpeg": args.image_jpeg}
    if args.chunk_starts == "all" or (args.chunk_starts == "auto" and every == 1):
        if args.image_shift or args.image_jpeg:
            return RenderedSteps(dataset, every=1, **augment)
        return dataset
    return RenderedSteps(dataset, **augment)


def _run_finetune(args: argparse.Namespace) -> None:
    from geco.finetune import finetune

    dataset = EpisodeDataset(args.data)
    out = finetune(
        args.source,
        _training_rows(dataset, args),
        args.output,
        _train_config(args),
        args.scale,
        args.alpha,
        args.resume,
        warm_fraction=args.warm_fraction,
        warm_noise=None if args.warm_noise is None else _warm_noise(args.warm_noise),
    )
    print(f"GeCO checkpoint written to {out}")


def _warm_noise(text: str) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--warm-noise must be two numbers LO,HI, got {text!r}") from None
    return low, high


def _run_calibrate(args: argparse.Namespace) -> None:
    from geco.calibration import calibrate_checkpoint

    summary = calibrate_checkpoint(
        args.checkpoint, EpisodeDataset(args.data), args.quantile, args.max_calls, seed=args.seed
    )
    print(json.dumps(summary, indent=2))


def _run_infer(args: argparse.Namespace) -> None:
    from dataclasses import replace

    from geco.calibration import dataset_requests
    from geco.policy import GeCOPolicy

    policy = GeCOPolicy.from_checkpoint(args.checkpoint)
    requests = [
        replace(r, max_steps=args.max_steps, tolerance=args.tolerance)
        for r in dataset_requests(EpisodeDataset(args.data), args.calls, args.seed)
    ]
    outputs = policy.infer(requests)
    print(f"{'call':>4} {'nfe':>4} {'converged':>9} {'ood_score':>9} {'ood':>5}  first action")
    for i, out in enumerate(outputs):
        first = np.array2string(out.actions[0], precision=3, suppress_small=True)
        flags = f"{out.converged!s:>9} {out.ood_score:>9.3f} {out.ood!s:>5}"
        print(f"{i:>4} {out.nfe:>4} {flags}  {first}")
    nfe = np.array([o.nfe for o in outputs])
    print(f"mean NFE {nfe.mean():.2f} (K_max {args.max_steps or policy.cfg.sampler.max_steps})")


def _run_toy(args: argparse.Namespace) -> None:
    from geco.toy import make_toy_dataset

    out = make_toy_dataset(
        args.output,
        episodes_per_label=args.episodes_per_label,
        with_prompt=args.prompt,
        with_image=args.image,
        seed=args.seed,
    )
    print(f"toy dataset written to {out}")


def _run_collect(args: argparse.Namespace) -> None:
    from geco.sim.collect import collect
    from geco.sim.envs import resolve_tasks

    summary = collect(
        resolve_tasks(args.tasks),
        args.episodes,
        args.output,
        seed=args.seed,
        workers=args.workers,
        max_steps=args.max_steps,
        progress=not args.no_progress,
        fmt=args.format,
        cameras=[c.strip() for c in args.cameras.split(",") if c.strip()],
        image_size=args.image_size,
        render_every=args.render_every,
        proprio=args.proprio,
    )
    print(json.dumps(summary, indent=2))


def _run_eval(args: argparse.Namespace) -> None:
    from geco.sim.envs import resolve_tasks
    from geco.sim.evaluate import evaluate, markdown_table, write_eval
    from geco.sim.planner import PlannerSpec
    from geco.sim.rollout import EvalSettings

    if (args.checkpoint is None) == (args.server is None):
        raise ValueError("give a checkpoint folder or --server URL (one of them)")
    if args.server is not None and "://" not in args.server:
        raise ValueError(f"--server must be a URL such as ws://127.0.0.1:8000, got {args.server!r}")
    settings = EvalSettings(
        tasks=resolve_tasks(args.tasks),
        episodes=args.episodes,
        seed=args.seed,
        max_steps=args.max_steps,
        tolerance=args.tolerance,
        episode_steps=args.episode_steps,
        batch=args.batch,
        workers=args.workers,
        progress=not args.no_progress,
        jpeg_quality=args.jpeg_quality,
    )
    summary, results = evaluate(PlannerSpec(args.server or args.checkpoint), settings)
    print(markdown_table(summary), end="")
    if args.out:
        print(f"written to {write_eval(args.out, summary, results)}")


def _run_ood(args: argparse.Namespace) -> None:
    if args.per_call:
        _run_ood_per_call(args)
        return
    from geco.sim.envs import resolve_tasks
    from geco.sim.shift_bench import (
        ShiftSettings,
        markdown,
        quick_settings,
        run_shift_benchmark,
        write_report,
        write_served,
    )

    common = {
        "shifts": tuple(s.strip() for s in args.shifts.split(",") if s.strip()),
        "budget": args.budget,
        "drift": args.drift,
        "quantile": args.quantile,
        "seed": args.seed,
        "batch": args.batch,
        "workers": args.workers,
        "progress": not args.no_progress,
    }
    if args.quick:
        settings = quick_settings(**common, episode_steps=min(args.episode_steps, 40))
    else:
        settings = ShiftSettings(
            id_tasks=resolve_tasks(args.id_tasks),
            ood_tasks=resolve_tasks(args.ood_tasks),
            calibration_episodes=args.calibration_episodes or 30,
            episodes=args.episodes,
            ood_episodes=args.ood_episodes,
            shift_episodes=args.shift_episodes,
            episode_steps=args.episode_steps,
            **common,
        )
    report = run_shift_benchmark(args.checkpoint, args.baseline, settings)
    print(markdown(report), end="")
    if args.out:
        print(f"written to {write_report(args.out, report)}")
    if args.write:
        write_served(args.checkpoint, report)
        print(f"calibration written to {args.checkpoint}/config.json")


def _run_ood_per_call(args: argparse.Namespace) -> None:
    from geco.sim.envs import resolve_tasks
    from geco.sim.ood import OODSettings, markdown_table, run_ood, write_ood
    from geco.sim.planner import PlannerSpec

    settings = OODSettings(
        id_tasks=resolve_tasks(args.id_tasks),
        ood_tasks=resolve_tasks(args.ood_tasks),
        episodes=args.episodes,
        calibration_episodes=args.calibration_episodes or 10,
        ood_episodes=args.ood_episodes,
        max_steps=args.max_steps,
        tolerance=args.tolerance,
        calls_per_episode=args.calls_per_episode,
        quantile=args.quantile,
        episode_steps=args.episode_steps,
        seed=args.seed,
        batch=args.batch,
        workers=args.workers,
        progress=not args.no_progress,
    )
    baseline = PlannerSpec(args.baseline) if args.baseline else None
    report = run_ood(PlannerSpec(args.checkpoint), baseline, settings, None, args.write_thresholds)
    print(markdown_table(report), end="")
    if args.out:
        print(f"written to {write_ood(args.out, report)}")


def serve(argv: Sequence[str]) -> int:
    """``geco serve ARGS...``: the installed ``geco-serve`` console script with ARGS, found by
    its entry point (geco/ imports nothing of the server)."""
    found = list(entry_points(group="console_scripts", name=SERVE_SCRIPT))
    if not found:
        print(
            f"geco serve: error: the server is not installed (no {SERVE_SCRIPT!r} console "
            "script); install the geco-serve package, which provides geco_server",
            file=sys.stderr,
        )
        return 2
    server_main = found[0].load()
    code = server_main(list(argv))
    return code if isinstance(code, int) else int(code is not None)


COMMANDS = {
    "train": _run_train,
    "finetune": _run_finetune,
    "calibrate": _run_calibrate,
    "infer": _run_infer,
    "toy-data": _run_toy,
    "collect": _run_collect,
    "eval": _run_eval,
    "ood": _run_ood,
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["serve"]:  # the server's own `geco-serve`
        return serve(argv[1:])
    if argv[:1] == ["score"]:  # batch offline scoring is the client's `geco-score`
        from geco_client.score import main as score_main

        return score_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        COMMANDS[args.command](args)
    except (GeCOError, ClientError, ValueError, ValidationError) as exc:
        print(f"geco {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
