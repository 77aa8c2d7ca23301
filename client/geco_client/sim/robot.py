"""``geco-robot``: Meta-World tasks in MuJoCo against a policy server, watched live.

    geco-robot ws://127.0.0.1:8000 --task drawer-close,window-open --episodes 3
    geco-robot grpc://127.0.0.1:8001 --task hammer --stop-on-ood --render rollout.gif

Prints every planning call (NFE, round-trip latency, OOD score and flag) and every episode's
outcome, then a per-task summary; ``--json`` writes it all. Exit status 0, or 2 on a usage,
connection or server error (with the message, never a traceback).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from geco_client.broker import ActionChunkBroker
from geco_client.errors import ClientError
from geco_client.images import DEFAULT_JPEG_QUALITY, ENCODINGS
from geco_client.remote import connect
from geco_client.sim.envs import (
    EVAL_SEED_BASE,
    STATE_DIM,
    SimulatorUnavailable,
    resolve_tasks,
)
from geco_client.sim.loop import (
    CallRecord,
    EpisodeReport,
    LoopSettings,
    SlowedPolicy,
    run_episode,
)
from geco_client.sim.views import Views
from geco_client.watchdog import OODWatchdog

DEFAULT_TASKS = "drawer-close,button-press-topdown"
#: Meta-World's control rate: 5 physics steps of 2.5 ms per action (``env.dt`` = 12.5 ms).
CONTROL_HZ = 80.0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="geco-robot", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "url", help="server URL: ws://, wss://, grpc://, grpcs://, http://, https://"
    )
    parser.add_argument("--task", default=DEFAULT_TASKS, help="comma list, mt10 or held-out")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task")
    parser.add_argument("--seed", type=int, default=0, help="layout seed offset (eval range)")
    parser.add_argument("--episode-steps", type=int, default=200, help="steps per episode")
    parser.add_argument("--model", default=None, help="model name (default: the server's)")
    parser.add_argument("--api-key", default=os.environ.get("GECO_API_KEY"), help="or GECO_API_KEY")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds per call")
    parser.add_argument("--connect-timeout", type=float, default=30.0, help="retry window")
    parser.add_argument("--replan-steps", type=int, default=None, help="default: the model's")
    parser.add_argument("--prefetch", action="store_true", help="plan the next chunk ahead")
    start = parser.add_mutually_exclusive_group()
    start.add_argument(
        "--warm-start",
        dest="warm_start",
        action="store_const",
        const=True,
        default=None,
        help="send the unexecuted actions as prev_actions (default: as the model's metadata "
        "says it was tuned to be called)",
    )
    start.add_argument(
        "--cold",
        dest="warm_start",
        action="store_const",
        const=False,
        help="replan every call from noise, whatever the model's metadata says",
    )
    parser.add_argument(
        "--real-time",
        action="store_true",
        help="real-time chunking: plan ahead by the measured delay, committing those actions",
    )
    parser.add_argument(
        "--latency-ms", type=float, default=0.0, help="extra simulated latency per call"
    )
    parser.add_argument(
        "--control-hz",
        type=float,
        default=None,
        help=f"control rate in wall-clock time (default: as fast as possible; "
        f"{CONTROL_HZ:g}, Meta-World's, with --real-time or --latency-ms)",
    )
    parser.add_argument(
        "--stop-on-ood",
        action="store_true",
        help="end an episode when the OOD watchdog fires (by default the model's calibrated "
        "episode-level test; see --ood-rule)",
    )
    parser.add_argument(
        "--ood-rule",
        choices=["episode", "call"],
        default=None,
        help="episode: the model's episode test (the default when it serves one); call: the "
        "first call the server flags",
    )
    parser.add_argument(
        "--ood-threshold", type=float, default=None, help="per-call rule on ood_score > this"
    )
    parser.add_argument(
        "--image-encoding",
        choices=ENCODINGS,
        default="raw",
        help="send camera images raw, or as JPEG or PNG (needs geco-client[images])",
    )
    parser.add_argument(
        "--jpeg-quality", type=int, default=DEFAULT_JPEG_QUALITY, help="JPEG quality, 1-100"
    )
    parser.add_argument("--render", type=Path, default=None, help="write a .gif (or .mp4)")
    parser.add_argument("--render-every", type=int, default=2, help="frame every N steps")
    parser.add_argument("--size", default="320x240", help="frame WIDTHxHEIGHT")
    parser.add_argument("--json", type=Path, default=None, help="write the report as JSON")
    parser.add_argument("--quiet", action="store_true", help="episodes and summary only")
    return parser


def _print_call(report: EpisodeReport, call: CallRecord) -> None:
    flag = "  OOD" if call.ood else ""
    print(
        f"  {report.task} seed {report.seed} step {call.step:3d}: nfe {call.nfe:2d}  "
        f"{call.latency_ms:6.1f} ms  ood_score {call.ood_score:6.2f}{flag}",
        flush=True,
    )


def summarize(reports: Sequence[EpisodeReport]) -> dict[str, Any]:
    per_task: dict[str, Any] = {}
    for task in dict.fromkeys(r.task for r in reports):
        rs = [r for r in reports if r.task == task]
        calls = [c for r in rs for c in r.calls]
        latency = [c.latency_ms for c in calls]
        per_task[task] = {
            "episodes": len(rs),
            "success": float(np.mean([r.success for r in rs])),
            "mean_nfe": float(np.mean([c.nfe for c in calls])) if calls else 0.0,
            "calls": len(calls),
            "ood_calls": sum(c.ood for c in calls),
            "ood_stops": sum(r.ood_stop is not None for r in rs),
            "latency_ms_p50": float(np.percentile(latency, 50)) if calls else 0.0,
            "latency_ms_p95": float(np.percentile(latency, 95)) if calls else 0.0,
        }
    return {
        "per_task": per_task,
        "success": float(np.mean([t["success"] for t in per_task.values()])),
        "episodes": len(reports),
    }


def _video_path(base: Path, report: EpisodeReport, many: bool) -> Path:
    return base.with_name(f"{base.stem}-{report.task}-{report.seed}{base.suffix}") if many else base


def run(args: argparse.Namespace) -> dict[str, Any]:
    tasks = resolve_tasks(args.task)
    if args.episodes < 1 or not 1 <= args.episode_steps <= 500 or args.seed < 0:
        raise ValueError("--episodes must be >= 1, --episode-steps in [1, 500], --seed >= 0")
    width, _, height = args.size.partition("x")
    if not (width.isdigit() and height.isdigit()):
        raise ValueError(f"--size must be WIDTHxHEIGHT, got {args.size!r}")
    if args.render is not None:
        from geco_client.sim.video import check_target

        check_target(args.render)
        os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen; must precede importing mujoco
    if args.latency_ms < 0:
        raise ValueError(f"--latency-ms must be >= 0, got {args.latency_ms}")
    hz = args.control_hz
    if hz is None:
        hz = CONTROL_HZ if (args.real_time or args.latency_ms) else 0.0
    if hz < 0:
        raise ValueError(f"--control-hz must be >= 0, got {hz}")
    settings = LoopSettings(
        control_period_s=1.0 / hz if hz else 0.0,
        episode_steps=args.episode_steps,
        stop_on_ood=args.stop_on_ood,
        render_every=args.render_every if args.render else 0,
        width=int(width),
        height=int(height),
    )
    from geco_client.sim.envs import TaskEnv

    remote = connect(
        args.url,
        args.api_key,
        args.timeout,
        model=args.model,
        connect_timeout=args.connect_timeout,
        image_encoding=args.image_encoding,
        quality=args.jpeg_quality,
    )
    link = SlowedPolicy(remote, args.latency_ms / 1e3) if args.latency_ms else remote
    watchdog = OODWatchdog(link, args.ood_threshold, mode=args.ood_rule)
    broker = ActionChunkBroker(
        watchdog,
        args.replan_steps,
        prefetch=args.prefetch,
        warm_start=args.warm_start,
        real_time=args.real_time,
    )
    meta = remote.get_server_metadata()
    views = Views.of_spec(meta.get("observation_spec") or ())  # before mujoco is imported
    print(
        f"connected to {remote.url}: model {meta.get('model')} v{meta.get('version')}, "
        f"replanning {'warm' if broker.warm_start else 'cold'} every {broker.replan_steps} of "
        f"{meta['action_spec']['horizon']} actions"
        + "".join(f", camera {camera} {size}x{size}" for _, camera, size in views.cameras)
        + (f", state {views.state_dim}-D" if views.state_dim != STATE_DIM else ""),
        flush=True,
    )
    reports: list[EpisodeReport] = []
    videos: list[str] = []
    many = len(tasks) * args.episodes > 1
    started = time.perf_counter()
    with broker:
        for task in tasks:
            env = TaskEnv(task)
            try:
                for episode in range(args.episodes):
                    seed = EVAL_SEED_BASE + args.seed + episode
                    frames: list[np.ndarray] | None = [] if args.render else None
                    on_call = (lambda *_: None) if args.quiet else _print_call
                    report = run_episode(
                        broker, watchdog, env, seed, settings, on_call, frames, views
                    )
                    reports.append(report)
                    _print_episode(report)
                    if frames:
                        from geco_client.sim.video import write_video

                        path = _video_path(args.render, report, many)
                        videos.append(str(write_video(path, frames, fps=20 / args.render_every)))
                        print(f"  video: {path}", flush=True)
            finally:
                env.close()
    summary = summarize(reports)
    summary["wall_seconds"] = round(time.perf_counter() - started, 2)
    summary["videos"] = videos
    _print_summary(summary)
    if args.json:
        payload = {**summary, "url": remote.url, "episodes_detail": [asdict(r) for r in reports]}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1) + "\n")
    return summary


def _print_episode(report: EpisodeReport) -> None:
    outcome = "success" if report.success else "failure"
    stop = ""
    if report.ood_stop is not None:
        o = report.ood_stop
        stop = f", OOD ({o.mode} rule) at call {o.call}, step {o.step} (score {o.score:.2f})"
    print(
        f"{report.task} seed {report.seed}: {outcome} after {report.steps} steps, "
        f"{len(report.calls)} calls, mean NFE {report.mean_nfe:.2f}{stop}",
        flush=True,
    )


def _print_summary(summary: dict[str, Any]) -> None:
    print("| task | episodes | success | mean NFE | calls | OOD calls | p50 ms | p95 ms |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for task, t in summary["per_task"].items():
        print(
            f"| {task} | {t['episodes']} | {t['success']:.2f} | {t['mean_nfe']:.2f} | "
            f"{t['calls']} | {t['ood_calls']} | {t['latency_ms_p50']:.1f} | "
            f"{t['latency_ms_p95']:.1f} |"
        )
    print(f"mean success {summary['success']:.2f} over {summary['episodes']} episodes")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(args)
    except (ClientError, SimulatorUnavailable, ValueError, RuntimeError, OSError) as exc:
        print(f"geco-robot: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
