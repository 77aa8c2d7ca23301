"""``geco train``, ``finetune``, ``calibrate``, ``infer`` and ``toy-data``: their flags and runs.

Each flag comes from the object that takes its value (``geco.flags``). The flag groups import
torch, so they are built only when their command runs.
"""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING

from geco.config import ActionSpec, EncoderConfig, GeCOConfig, MLPConfig, ObjectiveConfig
from geco.flags import Flags
from geco_client.lerobot.mapping import KeyMapping

if TYPE_CHECKING:
    from geco.data import EpisodeDataset
    from geco.training import TrainConfig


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


def train_arguments(parser: argparse.ArgumentParser) -> None:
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


def finetune_arguments(parser: argparse.ArgumentParser) -> None:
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


def calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint")
    parser.add_argument("--data", required=True, help="held-out in-distribution dataset")
    _calibrate_flags().add_to(parser)


def _request_flags() -> Flags:
    """A planning call's per-request overrides (``None``: the checkpoint's sampler's)."""
    from geco.policy import PolicyRequest

    return Flags(
        PolicyRequest,
        "max_steps tolerance",
        help={"max_steps": "K_max override", "tolerance": "τ override"},
    )


def infer_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint")
    parser.add_argument("--data", required=True, help="dataset to draw observations from")
    parser.add_argument("--calls", type=int, default=16, help="planning calls (default 16)")
    _request_flags().add_to(parser)
    parser.add_argument("--seed", type=int, default=0, help="seed of the calls' draw")


def _toy_flags() -> Flags:
    from geco.toy import make_toy_dataset

    return Flags(
        make_toy_dataset,
        "episodes_per_label with_prompt with_image seed",
        flags={"with_prompt": "--prompt", "with_image": "--image"},
        defaults={"episodes_per_label": 64},
        help={"with_prompt": "add a prompt feature", "with_image": "add a 16x16 image feature"},
    )


def toy_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--output", required=True)
    _toy_flags().add_to(parser)


def run_train(args: argparse.Namespace) -> None:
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


def run_finetune(args: argparse.Namespace) -> None:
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


def run_calibrate(args: argparse.Namespace) -> None:
    from geco.calibration import calibrate_checkpoint
    from geco.data import EpisodeDataset

    dataset = EpisodeDataset(args.data)
    summary = calibrate_checkpoint(args.checkpoint, dataset, **_calibrate_flags().values(args))
    print(json.dumps(summary, indent=2))


def run_infer(args: argparse.Namespace) -> None:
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


def run_toy(args: argparse.Namespace) -> None:
    from geco.toy import make_toy_dataset

    out = make_toy_dataset(args.output, **_toy_flags().values(args))
    print(f"toy dataset written to {out}")
