"""The robot-side control loop in MuJoCo: one Meta-World episode against a remote policy.

Each control step sends the observation through an ``ActionChunkBroker`` (which asks the
server for a new chunk every ``replan_steps`` steps) wrapped around an ``OODWatchdog``; the
episode ends at success, after ``episode_steps`` steps, or — with ``stop_on_ood`` — at the
first planning call the watchdog flags. Planning call j of an episode with layout seed s asks
for noise seed ``s * 1024 + j``, as ``geco eval`` does, so a run is reproducible. ``views``
(the model's, from its observation spec) cuts the state to the model's width and renders its
cameras, for the observations the broker sends only.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from geco_client.broker import ActionChunkBroker
from geco_client.policy import BasePolicy
from geco_client.sim.envs import TaskEnv, observation
from geco_client.sim.views import Views
from geco_client.watchdog import OODStop, OODWatchdog

CALL_SEED_STRIDE = 1024  # > the most planning calls an episode can make


@dataclass
class CallRecord:
    step: int  # the control step whose observation was sent
    nfe: int
    latency_ms: float  # the client's round trip
    ood_score: float
    ood: bool
    warm_started: bool = False  # the server started from the chunk's unexecuted actions
    inference_delay: int = 0  # real-time mode: the actions committed while it computed


@dataclass
class EpisodeReport:
    task: str
    seed: int
    success: bool = False
    steps: int = 0
    calls: list[CallRecord] = field(default_factory=list)
    ood_stop: OODStop | None = None

    @property
    def mean_nfe(self) -> float:
        return float(np.mean([c.nfe for c in self.calls])) if self.calls else 0.0


@dataclass(frozen=True)
class LoopSettings:
    episode_steps: int = 200
    stop_on_ood: bool = False
    render_every: int = 0  # keep a frame every this many steps (0: none)
    width: int = 320
    height: int = 240
    # Seconds per control step in wall-clock time (0: as fast as the simulator runs). A robot
    # runs at its control rate whatever the server does: with a period, a slow call costs
    # control steps, which is what real-time chunking is for.
    control_period_s: float = 0.0


class SlowedPolicy(BasePolicy):
    """A remote policy whose every call takes ``latency_s`` longer: a slow network, simulated."""

    def __init__(self, policy: BasePolicy, latency_s: float) -> None:
        self.policy, self.latency_s = policy, latency_s

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        reply = self.policy.infer(obs)
        time.sleep(self.latency_s)  # the simulated link: the reply is late by this much
        return reply

    def reset(self) -> None:
        self.policy.reset()

    def get_server_metadata(self) -> dict[str, Any]:
        return self.policy.get_server_metadata()

    def close(self) -> None:
        self.policy.close()


def run_episode(
    broker: ActionChunkBroker,
    watchdog: OODWatchdog,
    env: TaskEnv,
    seed: int,
    settings: LoopSettings,
    on_call: Callable[[EpisodeReport, CallRecord], None] = lambda *_: None,
    frames: list[np.ndarray] | None = None,
    views: Views | None = None,
) -> EpisodeReport:
    """One episode from layout ``seed``; ``on_call`` sees every planning call as it returns."""
    from geco_client.sim.video import caption

    broker.reset()  # also resets the watchdog inside it
    broker.complete = (views or Views()).completer(env)
    report = EpisodeReport(env.task, seed)
    state = env.reset(seed)
    replan = broker.replan_steps
    lead = broker.prefetch_lead if broker.prefetch else 0
    tick = time.perf_counter()
    for step in range(settings.episode_steps):
        if settings.control_period_s:  # hold the control rate, as a robot's controller does
            tick += settings.control_period_s
            time.sleep(max(0.0, tick - time.perf_counter()))
        call = (step + lead) // replan  # the planning call this step's observation may start
        request: dict[str, Any] = {
            **observation(state, env.task),
            "seed": seed * CALL_SEED_STRIDE + call,
        }
        reply = broker.infer(request)
        if reply["replanned"]:  # a new chunk takes over at this step
            record = CallRecord(
                step,
                int(reply["nfe"]),
                float(reply["client_timing"]["round_trip_ms"]),
                float(reply["ood_score"]),
                bool(reply["ood"]),
                bool(reply.get("warm_started", False)),
                int(reply.get("inference_delay", 0)),
            )
            report.calls.append(record)
            on_call(report, record)
        if reply["ood_stop"] and report.ood_stop is None and watchdog.stop is not None:
            report.ood_stop = replace(watchdog.stop, step=step)  # the step it was seen at
        if settings.stop_on_ood and reply["ood_stop"]:  # before executing the flagged chunk
            break
        state, success = env.step(reply["actions"])
        report.steps = step + 1
        if frames is not None and settings.render_every and step % settings.render_every == 0:
            last = report.calls[-1] if report.calls else None
            text = [
                f"{env.task}  step {step + 1}  call {len(report.calls)}",
                f"NFE {last.nfe if last else 0}  ood {last.ood_score if last else 0:.1f}"
                + ("  OOD" if last and last.ood else ""),
            ]
            frames.append(caption(env.render(settings.width, settings.height), text))
        if success:
            report.success = True
            break
    return report
