"""The ``geco`` command: train, finetune, calibrate, infer, toy-data, collect, eval, ood.

``geco serve`` and ``geco score`` are aliases of the server's ``geco-serve`` and the client's
``geco-score``: the rest of the command line goes to them unchanged.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import TYPE_CHECKING

from pydantic import ValidationError

from geco.config import ActionSpec, EncoderConfig, GeCOConfig, MLPConfig, ObjectiveConfig
from geco.errors import GeCOError
from geco.flags import Flags
from geco_client.errors import ClientError
from geco_client.lerobot.mapping import KeyMapping

if TYPE_CHECKING:
    from geco.data import EpisodeDataset
    from geco.training import TrainConfig

#: The console script ``geco serve`` hands its arguments to (the geco_server package's).
SERVE_SCRIPT = "geco-serve"

# Each command's flags come from the object that takes their values (geco.flags): the defaults
# live there. The flag groups of the training and simulation commands import torch, so they
# are built only when their command runs (``geco --help`` and ``geco score`` stay torch-free).


def _train_flags() -> Flags:
    from geco.training import TrainConfig

    return Flags(
        TrainConfig,
        "steps batch_size lr warmup_steps weight_decay ema_decay grad_clip seed save_every device "
        "progress",
        help={
            "steps": "optimiser steps",
            "batch_size": "global batch",
            "lr": "peak learning rate",
            "warmup_steps": "steps of the learning rate's linear warm-up",
            "weight_decay": "AdamW's weight decay",
            "ema_decay": "decay of the weights' moving average (the checkpoint's weights)",
            "grad_clip": "largest gradient norm",
            "seed": "seed of the initialisation and the batches",
            "save_every": "checkpoint period in steps",
            "device": "cpu or cuda",
            "progress": "hide the progress bar",
        },
    )


def _objective_flags() -> Flags:
    noise = ObjectiveConfig.model_fields["warm_noise"].default
    return Flags(
        ObjectiveConfig,
        "scale alpha warm_fraction warm_noise",
        help={
            "scale": "λ of c(γ)",
            "alpha": "truncation onset α",
            "warm_fraction": "share of each batch trained on warm-start iterates (train: "
            f"default {ObjectiveConfig.model_fields['warm_fraction'].default}; finetune of a "
            "GeCO checkpoint: default 0.5)",
            "warm_noise": "σ range of the warm iterates' perturbation (default "
            f"{','.join(str(v) for v in noise)})",
        },
        unset=frozenset({"warm_fraction", "warm_noise"}),
    )


def _model_flags() -> tuple[Flags, ...]:
    """What ``train`` builds: the objective, action chunk, encoder and name."""
    return (
        Flags(
            ObjectiveConfig,
            "kind",
            flags={"kind": "--objective"},
            help={"kind": "GeCO's field, or a rectified-flow (rf) baseline"},
        ),
        Flags(
            ActionSpec,
            "horizon steps_per_call",
            help={
                "horizon": "T_a, actions per chunk",
                "steps_per_call": "actions executed per call",
            },
        ),
        Flags(
            EncoderConfig,
            "embed_dim prompt_dropout image_channels",
            help={
                "embed_dim": "condition token width E",
                "prompt_dropout": "share of training rows whose prompt is dropped",
                "image_channels": "the image encoder's stride-2 conv widths; as many layers "
                "as take the frame to 1 × 1 (six for 64 × 64) keep positions through its "
                "average pool",
            },
        ),
        Flags(GeCOConfig, "name", help={"name": "model name in config.json"}),
    )


def _row_flags() -> Flags:
    """How training's camera frames are augmented (``geco.sim.frames.RenderedSteps``)."""
    from geco.sim.frames import RenderedSteps

    return Flags(
        RenderedSteps.__init__,
        "shift jpeg",
        flags={"shift": "--image-shift", "jpeg": "--image-jpeg"},
        help={
            "shift": "random-shift augmentation of the images by up to N pixels (geco.sim.frames)",
            "jpeg": "half the training frames through a JPEG round trip at a quality drawn "
            "from [LO, HI], so the policy ignores what a robot sending JPEG adds (e.g. 50,95)",
        },
    )


def _train_data_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data", required=True, help="dataset folder: geco (see geco.data) or LeRobot"
    )
    parser.add_argument("--output", required=True, help="checkpoint folder to write")
    parser.add_argument("--resume", action="store_true", help="continue from OUTPUT/train_state")
    _train_flags().add_to(parser)
    _objective_flags().add_to(parser)


def _row_arguments(parser: argparse.ArgumentParser) -> None:
    """Which steps training samples, and how their camera frames are augmented."""
    parser.add_argument(
        "--chunk-starts", choices=["auto", "all", "rendered"], default="auto",
        help="steps a training chunk may start at: rendered frames only (a dataset collected "
        "with --render-every K), every step, or auto (rendered when the dataset says K > 1)",
    )  # fmt: skip
    _row_flags().add_to(parser)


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


#: The network a recipe builds when none is named.
_NETWORK = MLPConfig.model_fields["kind"].default


def _train_arguments(parser: argparse.ArgumentParser) -> None:
    from geco.recipe import NETWORK_DEFAULTS

    _train_data_arguments(parser)
    parser.add_argument(
        "--network",
        choices=sorted(NETWORK_DEFAULTS),
        default=_NETWORK,
        help=f"the field network (default {_NETWORK}, as geco.recipe.config_for_dataset's)",
    )
    parser.add_argument(
        "--network-config",
        default="{}",
        help="JSON overrides of the network config, e.g. '{\"hidden_dim\": 256}'",
    )
    for group in _model_flags():
        group.add_to(parser)
    _row_arguments(parser)
    _lerobot_arguments(parser)


def _finetune_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--from", dest="source", required=True, help="rectified-flow or GeCO checkpoint"
    )
    _train_data_arguments(parser)
    _row_arguments(parser)


def _calibrate_flags() -> Flags:
    from geco.calibration import calibrate_checkpoint

    return Flags(
        calibrate_checkpoint,
        "quantile max_calls seed",
        help={"quantile": "ID quantile", "max_calls": "planning calls drawn from --data"},
    )


def _calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint")
    parser.add_argument("--data", required=True, help="held-out in-distribution dataset")
    _calibrate_flags().add_to(parser)


def _request_flags() -> Flags:
    """A planning call's per-request overrides (``None``: the checkpoint's sampler's)."""
    from geco.policy import InferenceRequest

    return Flags(
        InferenceRequest,
        "max_steps tolerance",
        help={"max_steps": "K_max override", "tolerance": "τ override"},
    )


def _infer_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint")
    parser.add_argument("--data", required=True, help="dataset to draw observations from")
    parser.add_argument("--calls", type=int, default=16, help="planning calls (default 16)")
    _request_flags().add_to(parser)
    parser.add_argument("--seed", type=int, default=0, help="seed of the calls' draw")


def _collect_flags() -> Flags:
    from geco.sim.collect import FORMATS, collect

    return Flags(
        collect,
        "episodes seed workers max_steps progress fmt cameras image_size render_every proprio",
        flags={"fmt": "--format"},
        defaults={"episodes": 50},
        choices={"fmt": FORMATS},
        help={
            "episodes": "successful demos per task",
            "seed": "first layout seed",
            "workers": "collection processes",
            "max_steps": "steps per attempt",
            "progress": "hide the progress bar",
            "fmt": "geco (see geco.data) or a LeRobot v3.0 dataset (needs geco-serve[lerobot])",
            "cameras": "comma list of Meta-World cameras to render each step (corner, topview, …)",
            "image_size": "rendered pixels, square",
            "render_every": "render the frame before every K-th action only (held in between; "
            "training then starts chunks at rendered steps only, see geco.sim.frames)",
            "proprio": "the state is proprioception only: hand xyz + gripper (no object or goal)",
        },
    )


def _collect_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--output", required=True, help="dataset folder to write")
    parser.add_argument("--tasks", default="mt10", help="mt10, held-out or a comma list")
    _collect_flags().add_to(parser)


#: Help of the simulation settings the eval and ood commands share.
_SIM_HELP = {
    "tolerance": "τ override",
    "seed": "evaluation layout seed offset",
    "episode_steps": "episode horizon",
    "batch": "envs stepped side by side",
    "workers": "evaluation processes",
    "progress": "hide the progress bar",
}


def _eval_flags() -> Flags:
    from geco.sim.rollout import EvalSettings

    return Flags(
        EvalSettings,
        "tolerance seed episode_steps batch workers progress episodes max_steps jpeg_quality",
        help={
            **_SIM_HELP,
            "episodes": "episodes per task",
            "max_steps": "K_max (rf: Euler steps)",
            "jpeg_quality": "camera policies: JPEG-encode and decode each frame at this "
            "quality first",
        },
    )


def _eval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", nargs="?", default=None, help="checkpoint folder")
    parser.add_argument(
        "--server", default=None, help="evaluate a policy server instead (ws://, grpc://, http://)"
    )
    parser.add_argument("--out", default=None, help="folder for the JSON, markdown (and PNG)")
    parser.add_argument("--tasks", default="mt10", help="mt10, held-out or a comma list")
    _eval_flags().add_to(parser)


def _ood_flags() -> tuple[Flags, Flags]:
    """The settings both OOD experiments take (``geco.sim.ood.OODSettings``, whose defaults
    the shift benchmark runs with too), and the shift benchmark's own."""
    from geco.sim.ood import OODSettings
    from geco.sim.shift_bench import ShiftSettings

    shared = Flags(
        OODSettings,
        "tolerance seed episode_steps batch workers progress episodes calibration_episodes "
        "ood_episodes max_steps calls_per_episode quantile",
        help={
            **_SIM_HELP,
            "episodes": "ID test episodes per task",
            "calibration_episodes": "ID calibration episodes per task (default "
            f"{ShiftSettings.calibration_episodes}; --per-call: "
            f"{OODSettings.calibration_episodes})",
            "ood_episodes": "per held-out task",
            "max_steps": "--per-call: K_max",
            "calls_per_episode": "--per-call: J",
            "quantile": "ID calibration quantile",
        },
        unset=frozenset({"calibration_episodes"}),
    )
    shifts = Flags(
        ShiftSettings,
        "shifts shift_episodes budget drift",
        help={
            "shifts": "comma list of task, layout, sensor, instruction (geco.sim.shifts)",
            "shift_episodes": "per MT10 task and shift",
            "budget": "per-episode false-alarm budget",
            "drift": "the episode test's CUSUM k",
        },
    )
    return shared, shifts


def _ood_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="GeCO checkpoint folder")
    parser.add_argument("--out", default=None, help="folder for the JSON, markdown (and PNG)")
    parser.add_argument(
        "--baseline", default=None, help="rectified-flow checkpoint (FM-loss score)"
    )
    parser.add_argument("--id-tasks", default="mt10")
    parser.add_argument("--ood-tasks", default="held-out")
    for group in _ood_flags():
        group.add_to(parser)
    parser.add_argument(
        "--quick", action="store_true",
        help="a smoke run of every shift kind: 2 tasks, 2 held-out tasks, 2 episodes each",
    )  # fmt: skip
    parser.add_argument(
        "--write", action="store_true",
        help="serve the calibration: the contrast score, its per-call thresholds and the "
        "episode test go into the checkpoint's config.json",
    )  # fmt: skip
    parser.add_argument("--per-call", action="store_true", help="the §4.3 per-call experiment")
    parser.add_argument(
        "--write-thresholds", action="store_true",
        help="--per-call: store its thresholds in the checkpoints",
    )  # fmt: skip


def _toy_flags() -> Flags:
    from geco.toy import make_toy_dataset

    return Flags(
        make_toy_dataset,
        "episodes_per_label with_prompt with_image seed",
        flags={"with_prompt": "--prompt", "with_image": "--image"},
        defaults={"episodes_per_label": 64},
        help={"with_prompt": "add a prompt feature", "with_image": "add a 16x16 image feature"},
    )


def _toy_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--output", required=True)
    _toy_flags().add_to(parser)


def _run_train(args: argparse.Namespace) -> None:
    from geco.data import EpisodeDataset
    from geco.recipe import NETWORK_DEFAULTS, config_for_dataset
    from geco.training import Trainer

    dataset = EpisodeDataset(args.data, _lerobot_mapping(args))
    objective_kind, action, encoder, name = (g.values(args) for g in _model_flags())
    objective = ObjectiveConfig(**objective_kind, **_objective_flags().values(args))
    try:
        overrides = json.loads(args.network_config)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--network-config is not valid JSON ({exc})") from exc
    if not isinstance(overrides, dict):
        raise ValueError("--network-config must be a JSON object")
    # An explicit time_conditioning override is validated against the objective by the config.
    fields = {"time_conditioning": objective.kind == "rf"} | overrides
    network = NETWORK_DEFAULTS[args.network].model_validate(fields)
    cfg = config_for_dataset(
        dataset,
        network=network,
        objective=objective,
        encoder=EncoderConfig(**encoder),
        **action,
        **name,
    )
    rows = _training_rows(dataset, args)
    out = Trainer(cfg, _train_config(args), rows, args.output).run(resume=args.resume)
    print(f"checkpoint written to {out}")


def _train_config(args: argparse.Namespace) -> TrainConfig:
    from geco.training import TrainConfig

    return TrainConfig(**_train_flags().values(args))


def _training_rows(dataset: EpisodeDataset, args: argparse.Namespace) -> EpisodeDataset:
    """The rows training samples: every step, or the rendered ones (``--chunk-starts``),
    their frames augmented as ``--image-shift`` and ``--image-jpeg`` ask."""
    from geco.sim.frames import RenderedSteps, rendered_every

    every = rendered_every(dataset)
    augment = _row_flags().values(args)
    if args.chunk_starts == "all" or (args.chunk_starts == "auto" and every == 1):
        if augment["shift"] or augment["jpeg"]:
            return RenderedSteps(dataset, every=1, **augment)
        return dataset
    return RenderedSteps(dataset, **augment)


def _run_finetune(args: argparse.Namespace) -> None:
    from geco.data import EpisodeDataset
    from geco.finetune import finetune

    dataset = EpisodeDataset(args.data)
    out = finetune(
        args.source,
        _training_rows(dataset, args),
        args.output,
        _train_config(args),
        resume=args.resume,
        **_objective_flags().values(args),
    )
    print(f"GeCO checkpoint written to {out}")


def _run_calibrate(args: argparse.Namespace) -> None:
    from geco.calibration import calibrate_checkpoint
    from geco.data import EpisodeDataset

    dataset = EpisodeDataset(args.data)
    summary = calibrate_checkpoint(args.checkpoint, dataset, **_calibrate_flags().values(args))
    print(json.dumps(summary, indent=2))


def _run_infer(args: argparse.Namespace) -> None:
    from dataclasses import replace

    import numpy as np

    from geco.calibration import dataset_requests
    from geco.data import EpisodeDataset
    from geco.policy import GeCOPolicy

    policy = GeCOPolicy.from_checkpoint(args.checkpoint)
    overrides = _request_flags().values(args)
    requests = [
        replace(r, **overrides)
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

    out = make_toy_dataset(args.output, **_toy_flags().values(args))
    print(f"toy dataset written to {out}")


def _run_collect(args: argparse.Namespace) -> None:
    from geco.sim.collect import collect
    from geco.sim.envs import resolve_tasks

    summary = collect(
        resolve_tasks(args.tasks), output=args.output, **_collect_flags().values(args)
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
    settings = EvalSettings(tasks=resolve_tasks(args.tasks), **_eval_flags().values(args))
    summary, results = evaluate(PlannerSpec(args.server or args.checkpoint), settings)
    print(markdown_table(summary), end="")
    if args.out:
        print(f"written to {write_eval(args.out, summary, results)}")


#: The settings only the per-call experiment takes.
_PER_CALL_ONLY = ("max_steps", "tolerance", "calls_per_episode")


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

    shared, shifts = _ood_flags()
    values = {k: v for k, v in shared.values(args).items() if k not in _PER_CALL_ONLY}
    values |= shifts.values(args)
    if args.quick:
        sizes = ("episodes", "calibration_episodes", "ood_episodes", "shift_episodes")
        common = {k: v for k, v in values.items() if k not in sizes}
        common["episode_steps"] = min(common["episode_steps"], 40)
        settings = quick_settings(**common)
    else:
        settings = ShiftSettings(
            id_tasks=resolve_tasks(args.id_tasks),
            ood_tasks=resolve_tasks(args.ood_tasks),
            **values,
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
        **_ood_flags()[0].values(args),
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


@dataclass(frozen=True)
class Command:
    """One subcommand: its help line, the flags it takes, and what it runs."""

    help: str
    arguments: Callable[[argparse.ArgumentParser], None] | None
    run: Callable[[argparse.Namespace], None] | None


#: Every subcommand, in the order ``geco --help`` lists them. ``serve`` and ``score`` hand their
#: arguments on (their own ``--help`` is the other program's).
COMMANDS: dict[str, Command] = {
    "train": Command(
        "train a GeCO (or rectified-flow) policy on a dataset", _train_arguments, _run_train
    ),
    "finetune": Command(
        "plug-and-play: turn a rectified-flow checkpoint into a GeCO field; or train a GeCO "
        "checkpoint on warm-start iterates too (--warm-fraction)",
        _finetune_arguments,
        _run_finetune,
    ),
    "calibrate": Command(
        "set OOD thresholds from held-out in-distribution episodes",
        _calibrate_arguments,
        _run_calibrate,
    ),
    "infer": Command(
        "plan on observations drawn from a dataset and report", _infer_arguments, _run_infer
    ),
    "serve": Command(
        "serve the checkpoints of a model repository: HTTP + WebSocket on 8000, gRPC on 8001 "
        f"(the {SERVE_SCRIPT} command; see {SERVE_SCRIPT} --help)",
        None,
        None,
    ),
    "collect": Command(
        "Meta-World expert demonstrations with fresh layouts (successes only)",
        _collect_arguments,
        _run_collect,
    ),
    "eval": Command(
        "closed-loop Meta-World evaluation of a checkpoint or a policy server",
        _eval_arguments,
        _run_eval,
    ),
    "score": Command(
        "batch offline scoring of a recorded file on a server (see geco-score --help)",
        None,
        None,
    ),
    "ood": Command(
        "the OOD benchmark: per call and per episode, over task, layout, sensor and "
        "instruction shifts (--per-call: the paper's §4.3 per-call experiment)",
        _ood_arguments,
        _run_ood,
    ),
    "toy-data": Command(
        "write the toy multimodal dataset (for demos, tests)", _toy_arguments, _run_toy
    ),
}


def build_parser(commands: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``geco`` parser; the flags of ``commands`` only (default: every command's), since
    building a command's flags imports what takes their values."""
    parser = argparse.ArgumentParser(prog="geco", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, command in COMMANDS.items():
        if command.arguments is None:
            sub.add_parser(name, help=command.help, add_help=False)
            continue
        parser_ = sub.add_parser(name, help=command.help, description=command.help)
        if commands is None or name in commands:
            command.arguments(parser_)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["serve"]:  # the server's own `geco-serve`
        return serve(argv[1:])
    if argv[:1] == ["score"]:  # batch offline scoring is the client's `geco-score`
        from geco_client.score import main as score_main

        return score_main(argv[1:])
    args = build_parser(argv[:1]).parse_args(argv)
    run = COMMANDS[args.command].run
    assert run is not None  # serve and score returned above
    try:
        run(args)
    except (GeCOError, ClientError, ValueError, ValidationError) as exc:
        print(f"geco {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
