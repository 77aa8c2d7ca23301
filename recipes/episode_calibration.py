"""Calibrate a bundled model's episode-level OOD test for every call kind, and measure it.

    python -m recipes.episode_calibration --model models/geco-metaworld-mt10 --write
    python -m recipes.episode_calibration --model models/geco-metaworld-mt10 --targets

Episodes run as a robot runs them (``geco_client.sim.loop.run_episode``: an
``ActionChunkBroker`` around an ``OODWatchdog``) against the checkpoint called in process
(``recipes.local_policy.LocalPolicy``: the server's reply fields and metadata).

**Calibration** (``--write``): MT10 tasks under their own instructions, on layouts
``EVAL_SEED_BASE + CALIBRATION_SEED`` on (no table or training run uses them), each replanned by
every loop of ``CALIBRATION_LOOPS`` — cold (kinds ``first``, ``cold``), warm (``warm``) and
real-time with a held prefix of ``DELAY`` actions (``warm_prefix``). The per-kind, per-prompt
statistics are fitted on all of them; h is the largest of the loops' own thresholds
(``geco_client.episode.calibrate`` with ``groups``), so each loop keeps the budget. Only
``ood.episode`` of ``config.json`` changes; everything else is checked to stay byte-identical.

**Targets** (``--targets``): on layouts ``EVAL_SEED_BASE + TARGET_SEED`` on (held out from
training and calibration), the fraction of episodes the served test stops, per loop of
``TARGET_LOOPS`` (``default``: the broker with no options; ``real_time``: the broker's own
real-time chunking), for MT10 under their own instructions (in distribution), the held-out tasks
under their own instructions (task shift) and the held-out scenes under MT10 instructions
(scene-only shift, ``geco.sim.shifts.SCENE_TASK``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geco_client.broker import ActionChunkBroker
from geco_client.episode import Call, EpisodeTest, calibrate, upper_bound
from geco_client.policy import BasePolicy
from geco_client.sim.envs import EVAL_SEED_BASE, HELD_OUT, MT10, PROMPTS, TaskEnv
from geco_client.sim.loop import LoopSettings, run_episode
from geco_client.sim.views import Views
from geco_client.watchdog import OODWatchdog
from recipes.local_policy import FixedDelay, LocalPolicy, PromptAs, Recorder

CALIBRATION_SEED = 800_000  # calibration layouts: EVAL_SEED_BASE + 800000 on
TARGET_SEED = 900_000  # held-out layouts of the targets: EVAL_SEED_BASE + 900000 on
DELAY = 2  # the held prefix of the real-time calibration loop
CALIBRATION_LOOPS = ("cold", "warm", "prefix")
TARGET_LOOPS = ("default", "cold", "warm", "real_time")
BUDGET, CONFIDENCE, DRIFT = 0.05, 0.9, 0.5


def broker(policy: BasePolicy, loop: str) -> ActionChunkBroker:
    """The robot's broker of one loop; ``prefix`` is the warm loop whose warm calls each hold
    DELAY actions (``FixedDelay`` below the broker)."""
    if loop == "default":
        return ActionChunkBroker(policy)
    if loop == "real_time":
        return ActionChunkBroker(policy, real_time=True)
    if loop not in ("cold", "warm", "prefix"):
        raise ValueError(f"unknown loop {loop!r}")
    return ActionChunkBroker(policy, warm_start=loop != "cold")


@dataclass(frozen=True)
class Episode:
    loop: str
    group: str  # "id", "task" or "scene"
    task: str
    seed: int
    success: bool
    calls: tuple[Call, ...]
    stopped: bool  # the served test (or, in calibration, none) stopped it
    stop_call: int | None


def run_loop(
    local: LocalPolicy,
    loop: str,
    group: str,
    tasks: Sequence[str],
    episodes: int,
    seed: int,
    stop: bool,
    views: Views | None = None,
    progress: Callable[[str], None] = lambda _: None,
) -> list[Episode]:
    """``episodes`` per task of one loop; ``stop``: the served episode test watches (and ends
    an episode at its alarm), else the watchdog only classifies the calls."""
    from geco.sim.shifts import SCENE_TASK

    watchdog = OODWatchdog(local) if stop else OODWatchdog(local, mode="call")
    recorder = Recorder(watchdog)
    upper: BasePolicy = FixedDelay(recorder, DELAY) if loop == "prefix" else recorder
    if group == "scene":
        upper = PromptAs(upper, {PROMPTS[t]: PROMPTS[SCENE_TASK[t]] for t in tasks})
    chunks = broker(upper, loop)
    settings = LoopSettings(stop_on_ood=stop)
    out = []
    envs = {t: TaskEnv(t) for t in tasks}
    try:
        for i in range(episodes):
            for task in tasks:
                layout = EVAL_SEED_BASE + seed + i
                report = run_episode(chunks, watchdog, envs[task], layout, settings, views=views)
                s = report.ood_stop
                out.append(
                    Episode(
                        loop, group, task, layout, report.success, tuple(recorder.calls),
                        s is not None, None if s is None else s.call,
                    )
                )  # fmt: skip
            progress(f"{loop} {group}: {len(out)} episodes")
    finally:
        for env in envs.values():
            env.close()
    return out


def fit(episodes: Sequence[Episode], model: str) -> EpisodeTest:
    """The per-kind test on the calibration episodes, h per loop (the largest)."""
    return calibrate(
        [list(e.calls) for e in episodes],
        BUDGET,
        DRIFT,
        "identity",
        CONFIDENCE,
        per_prompt=True,
        groups=[e.loop for e in episodes],
        calibration={
            "data": "meta-world client loops (cold, warm, prefix d=2): " + ",".join(MT10),
            "episodes_per_task": len(episodes) // (len(MT10) * len(CALIBRATION_LOOPS)),
            "seed": CALIBRATION_SEED,
            "recipe": f"python -m recipes.episode_calibration --model {model} --write",
        },
    )


def write_episode_test(model: Path, test: EpisodeTest) -> None:
    """Replace ``ood.episode`` of ``config.json``; every other byte of the file stays."""
    from geco.checkpoint import load_config
    from geco.sim.served_calibration import episode_config

    path = model / "config.json"
    before = path.read_text()
    cfg = load_config(model)
    episode = episode_config(test)
    episode = type(episode).model_validate(episode.model_dump())  # every field set, so written
    new = cfg.model_copy(update={"ood": cfg.ood.model_copy(update={"episode": episode})})
    # Fields the file leaves out (defaults of fields newer than it) stay out.
    text = new.model_dump_json(indent=2, exclude_unset=True) + "\n"
    if _rest(text) != _rest(before):
        raise RuntimeError(f"{path}: more than ood.episode would change: not rewritten")
    path.write_text(text)


def _rest(text: str) -> str:
    """The config without its ``ood.episode``, as canonical JSON."""
    data = json.loads(text)
    data["ood"].pop("episode", None)
    return json.dumps(data, sort_keys=True)


def stop_rates(episodes: Sequence[Episode]) -> list[dict[str, Any]]:
    """Per (group, loop): episodes, stopped, the rate and its 90 % upper bound."""
    rows = []
    for key in dict.fromkeys((e.group, e.loop) for e in episodes):
        mine = [e for e in episodes if (e.group, e.loop) == key]
        stopped = sum(e.stopped for e in mine)
        rows.append(
            {
                "group": key[0],
                "loop": key[1],
                "episodes": len(mine),
                "stopped": stopped,
                "rate": round(stopped / len(mine), 4),
                "upper_90": round(upper_bound(stopped, len(mine), 0.9), 4),
                "success": round(float(np.mean([e.success for e in mine])), 4),
                "kinds": sorted({c.kind for e in mine for c in e.calls}),
            }
        )
    return rows


def _save(out: Path, name: str, data: Any) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / name).write_text(json.dumps(data, indent=1) + "\n")


def _episodes_json(episodes: Sequence[Episode]) -> list[dict[str, Any]]:
    return [
        {
            "loop": e.loop, "group": e.group, "task": e.task, "seed": e.seed,
            "success": e.success, "stopped": e.stopped, "stop_call": e.stop_call,
            "calls": [[c.kind, c.score] for c in e.calls],
        }
        for e in episodes
    ]  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m recipes.episode_calibration")
    parser.add_argument("--model", default="models/geco-metaworld-mt10", help="checkpoint folder")
    parser.add_argument("--write", action="store_true", help="calibrate and write ood.episode")
    parser.add_argument("--targets", action="store_true", help="measure the stop rates")
    parser.add_argument("--episodes", type=int, default=30, help="calibration: per task and loop")
    parser.add_argument("--id-episodes", type=int, default=10, help="targets: per MT10 task, loop")
    parser.add_argument("--shift-episodes", type=int, default=6, help="targets: per task, loop")
    parser.add_argument("--loops", default=",".join(TARGET_LOOPS), help="targets: loops")
    parser.add_argument("--out", default="runs/episode-calibration", help="JSON records")
    args = parser.parse_args(argv)
    if not (args.write or args.targets):
        parser.error("nothing to do: give --write and/or --targets")
    import torch

    torch.set_num_threads(1)
    model = Path(args.model)
    out = Path(args.out) / model.name

    def say(text: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)

    local = LocalPolicy(model)
    views = Views.of_spec(local.metadata["observation_spec"])
    if args.write:
        started = time.perf_counter()
        cal = [
            e
            for loop in CALIBRATION_LOOPS
            for e in run_loop(
                local, loop, "id", tuple(MT10), args.episodes, CALIBRATION_SEED, False, views, say
            )
        ]
        test = fit(cal, str(model))
        _save(out, "calibration.json", {"test": test.wire(), "episodes": _episodes_json(cal)})
        write_episode_test(model, test)
        say(f"calibrated on {len(cal)} episodes in {time.perf_counter() - started:.0f} s: "
            f"h = {test.threshold:.3f}, {dict(test.calibration)}")  # fmt: skip
        local = LocalPolicy(model)  # the metadata as now served
    if args.targets:
        started = time.perf_counter()
        loops = [x.strip() for x in args.loops.split(",") if x.strip()]
        runs: list[Episode] = []
        for loop in loops:
            runs += run_loop(
                local, loop, "id", tuple(MT10), args.id_episodes, TARGET_SEED, True, views, say
            )
            for group in ("task", "scene"):
                runs += run_loop(
                    local, loop, group, tuple(HELD_OUT), args.shift_episodes, TARGET_SEED, True,
                    views, say,
                )  # fmt: skip
        rows = stop_rates(runs)
        seconds = round(time.perf_counter() - started, 1)
        _save(out, "targets.json", {"rows": rows, "seconds": seconds,
                                    "episodes": _episodes_json(runs)})  # fmt: skip
        for row in rows:
            print(json.dumps({k: v for k, v in row.items()}))
        say(f"targets: {len(runs)} episodes in {seconds} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
