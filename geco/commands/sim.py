"""``geco collect``, ``eval`` and ``ood``: the Meta-World commands' flags and runs.

Each flag comes from the settings that take its value (``geco.flags``); the settings' modules
import torch, so the flags are built only when their command runs.
"""

from __future__ import annotations

import argparse
import json

from geco.flags import Flags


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


def collect_arguments(parser: argparse.ArgumentParser) -> None:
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


def eval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", nargs="?", default=None, help="checkpoint folder")
    parser.add_argument(
        "--server", default=None, help="evaluate a policy server instead (ws://, grpc://, http://)"
    )
    parser.add_argument("--out", default=None, help="folder for the JSON, markdown (and PNG)")
    parser.add_argument("--tasks", default="mt10", help="mt10, held-out or a comma list")
    _eval_flags().add_to(parser)


def _ood_flags() -> tuple[Flags, Flags]:
    """The settings both OOD experiments take (``geco.sim.call_detection``'s, whose defaults
    the shift benchmark runs with too), and the shift benchmark's own."""
    from geco.sim.call_detection import CallDetectionSettings
    from geco.sim.shift_detection import ShiftSettings

    shared = Flags(
        CallDetectionSettings,
        "tolerance seed episode_steps batch workers progress episodes calibration_episodes "
        "ood_episodes max_steps calls_per_episode quantile",
        help={
            **_SIM_HELP,
            "episodes": "ID test episodes per task",
            "calibration_episodes": "ID calibration episodes per task (default "
            f"{ShiftSettings.calibration_episodes}; --per-call: "
            f"{CallDetectionSettings.calibration_episodes})",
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


def ood_arguments(parser: argparse.ArgumentParser) -> None:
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


def run_collect(args: argparse.Namespace) -> None:
    from geco.sim.collect import collect
    from geco.sim.envs import resolve_tasks

    summary = collect(
        resolve_tasks(args.tasks), output=args.output, **_collect_flags().values(args)
    )
    print(json.dumps(summary, indent=2))


def run_eval(args: argparse.Namespace) -> None:
    from geco.commands.reports import eval_markdown, write_eval
    from geco.sim.envs import resolve_tasks
    from geco.sim.evaluate import evaluate
    from geco.sim.planner import PlannerSpec
    from geco.sim.rollout import EvalSettings

    if (args.checkpoint is None) == (args.server is None):
        raise ValueError("give a checkpoint folder or --server URL (one of them)")
    if args.server is not None and "://" not in args.server:
        raise ValueError(f"--server must be a URL such as ws://127.0.0.1:8000, got {args.server!r}")
    settings = EvalSettings(tasks=resolve_tasks(args.tasks), **_eval_flags().values(args))
    summary, results = evaluate(PlannerSpec(args.server or args.checkpoint), settings)
    print(eval_markdown(summary), end="")
    if args.out:
        print(f"written to {write_eval(args.out, summary, results)}")


#: The settings only the per-call experiment takes.
_PER_CALL_ONLY = ("max_steps", "tolerance", "calls_per_episode")


def run_ood(args: argparse.Namespace) -> None:
    if args.per_call:
        _run_ood_per_call(args)
        return
    from geco.commands.reports import shift_markdown, write_shift_detection
    from geco.sim.envs import resolve_tasks
    from geco.sim.planner import PlannerSpec
    from geco.sim.served_calibration import write_served
    from geco.sim.shift_detection import ShiftSettings, quick_settings, run_shift_detection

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
    baseline = PlannerSpec(args.baseline) if args.baseline else None
    report = run_shift_detection(PlannerSpec(args.checkpoint), baseline, settings)
    data = report.to_json()
    print(shift_markdown(data), end="")
    if args.out:
        print(f"written to {write_shift_detection(args.out, data)}")
    if args.write:
        write_served(args.checkpoint, report.served, report.settings)
        print(f"calibration written to {args.checkpoint}/config.json")


def _run_ood_per_call(args: argparse.Namespace) -> None:
    from geco.commands.reports import call_detection_markdown, write_call_detection
    from geco.sim.call_detection import CallDetectionSettings, run_call_detection
    from geco.sim.envs import resolve_tasks
    from geco.sim.planner import PlannerSpec

    settings = CallDetectionSettings(
        id_tasks=resolve_tasks(args.id_tasks),
        ood_tasks=resolve_tasks(args.ood_tasks),
        **_ood_flags()[0].values(args),
    )
    baseline = PlannerSpec(args.baseline) if args.baseline else None
    report = run_call_detection(
        PlannerSpec(args.checkpoint), baseline, settings, None, args.write_thresholds
    ).to_json()
    print(call_detection_markdown(report), end="")
    if args.out:
        print(f"written to {write_call_detection(args.out, report)}")
