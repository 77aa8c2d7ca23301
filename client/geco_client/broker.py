"""``ActionChunkBroker``: one action per control step from the last planned chunk.

The server plans a chunk of ``horizon`` actions; the robot executes ``replan_steps`` of them
(the model's ``steps_per_call`` by default) and asks again. With no options the broker replans
the way the model says it was tuned and calibrated to be called (its metadata's
``replanning``: ``mode`` cold or warm, ``steps_per_call``); an explicit ``warm_start=False``
or ``True`` overrides it. Modes:

- cold: the call blocks the control step at which the chunk runs out of executed steps;
- ``prefetch=True``: the next chunk is requested ``prefetch_lead`` control steps before the
  switch, from that step's observation, on a background thread; its first ``prefetch_lead``
  actions are then in the past and execution starts at index ``prefetch_lead``;
- ``warm_start=True``: each replanning call sends the unexecuted rest of the current chunk as
  ``prev_actions`` (the server starts its descent there instead of from noise);
- ``real_time=True`` (implies ``warm_start``): real-time chunking. The next call starts on a
  background thread when the steps left before the switch fall to the estimated delay d, with
  ``prev_actions`` = the unexecuted rest and ``inference_delay`` = d: the d actions that will
  execute while it computes are committed, and the reply's first d actions are exactly them.
  The robot keeps executing the current chunk meanwhile; the new chunk is swapped in when it
  arrives, at the index of the current step (it is aligned to the observation it was planned
  from). d is estimated conservatively, as RTC does: the most control steps any of the last
  ``delay_window`` calls took to come back.

``complete``, when set, adds to an observation what is too costly to make at every control
step (a camera frame: ``geco_client.sim.views``). It is called on the calling thread, before
any background call starts, and only for the observations that are sent.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from geco_client.policy import BasePolicy

__all__ = ["ActionChunkBroker"]


class ActionChunkBroker(BasePolicy):
    """Wraps a chunk policy; ``infer`` returns ``actions`` of shape ``[action_dim]`` plus the
    chunk's reply fields (``nfe``, ``ood``, …), ``replanned`` (whether this step switched to a
    new chunk), ``chunk_step`` (the index of this action in its chunk) and, in real-time mode,
    ``inference_delay`` (the d the chunk was asked with).

    ``warm_start``: None follows the model's metadata (``replanning.mode``); True or False
    forces warm or cold replanning."""

    def __init__(
        self,
        policy: BasePolicy,
        replan_steps: int | None = None,
        *,
        prefetch: bool = False,
        prefetch_lead: int = 1,
        warm_start: bool | None = None,
        real_time: bool = False,
        delay_window: int = 5,
        complete: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    ) -> None:
        metadata = policy.get_server_metadata()
        action = metadata.get("action_spec") or {}
        advice = metadata.get("replanning") or {}
        if replan_steps is None:
            replan_steps = advice.get("steps_per_call", action.get("steps_per_call"))
            if replan_steps is None:
                raise ValueError("replan_steps is needed: the policy's metadata has none")
        horizon = action.get("horizon")
        if replan_steps < 1 or (horizon is not None and replan_steps > horizon):
            raise ValueError(f"replan_steps must lie in [1, horizon={horizon}], got {replan_steps}")
        if prefetch and real_time:
            raise ValueError("prefetch and real_time are two ways of planning ahead: pick one")
        if prefetch and not 1 <= prefetch_lead <= replan_steps:
            raise ValueError(f"prefetch_lead must lie in [1, {replan_steps}], got {prefetch_lead}")
        if prefetch and horizon is not None and prefetch_lead + replan_steps > horizon:
            raise ValueError(
                f"prefetch_lead + replan_steps must be <= horizon={horizon}, "
                f"got {prefetch_lead} + {replan_steps}"
            )
        if delay_window < 1:
            raise ValueError(f"delay_window must be >= 1, got {delay_window}")
        self.policy = policy
        self.replan_steps = int(replan_steps)
        self.prefetch = prefetch
        self.prefetch_lead = prefetch_lead
        self.real_time = real_time
        if warm_start is None:  # the model's advice; a server without it: cold
            warm_start = advice.get("mode") == "warm"
        self.warm_start = warm_start or real_time
        self.complete = complete
        self._executor: ThreadPoolExecutor | None = None
        self._pending: Future[dict[str, Any]] | None = None
        self._reply: dict[str, Any] | None = None
        self._offset = 0  # index in the chunk of the first action executed
        self._step = 0  # actions of this chunk executed so far
        # Real-time mode: the d asked of the pending call, control steps since it started,
        # and the steps the last calls took to come back (the delay estimate's window).
        self._asked_delay = 0
        self._since_request = 0
        self._delays: collections.deque[int] = collections.deque(maxlen=delay_window)

    @property
    def in_flight(self) -> bool:
        """A planning call started ahead (prefetch, real time) has not come back yet."""
        return self._pending is not None and not self._pending.done()

    @property
    def delay_estimate(self) -> int:
        """Control steps the next call is expected to take: the most of the last few."""
        return max(self._delays, default=0)

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        if self.real_time:
            return self._infer_real_time(obs)
        replanned = False
        if self._reply is None or self._step >= self.replan_steps:
            if self._pending is not None:
                pending, self._pending = self._pending, None
                self._reply, self._offset = pending.result(), self.prefetch_lead
            else:
                self._reply, self._offset = self.policy.infer(self._request(obs)), 0
            self._step, replanned = 0, True
        elif self.prefetch and self._step == self.replan_steps - self.prefetch_lead:
            self._pending = self._pool().submit(self.policy.infer, self._sent(obs))
        return self._emit(replanned)

    # --- real-time chunking -----------------------------------------------------------------

    def _infer_real_time(self, obs: dict[str, Any]) -> dict[str, Any]:
        replanned = False
        if self._reply is None:  # the episode's first chunk: nothing to execute meanwhile
            self._reply, self._offset, self._step = self.policy.infer(self._sent(obs)), 0, 0
            replanned = True
        horizon = len(self._reply["actions"])
        pending = self._pending
        if pending is not None and (pending.done() or self._offset + self._step >= horizon):
            self._swap(pending.result())  # blocks only when the current chunk has run out
            replanned = True
        if self._pending is None and self._steps_left() <= self.delay_estimate:
            self._launch(obs)
        out = self._emit(replanned)
        out["inference_delay"] = self._reply.get("_asked_delay", 0)
        if self._pending is not None:
            self._since_request += 1
        return out

    def _steps_left(self) -> int:
        """Steps of the current chunk before the switch the default mode would make."""
        return self.replan_steps - (self._offset + self._step)

    def _launch(self, obs: dict[str, Any]) -> None:
        reply = self._reply
        assert reply is not None
        index = self._offset + self._step
        prev = np.asarray(reply["actions"][index:], dtype=np.float32)
        delay = min(self.delay_estimate, len(prev), self.replan_steps)
        request = {**self._sent(obs), "prev_actions": prev, "inference_delay": delay}
        self._asked_delay, self._since_request = delay, 0
        self._pending = self._pool().submit(self.policy.infer, request)

    def _swap(self, reply: dict[str, Any]) -> None:
        """Take the new chunk; it is aligned to the observation it was planned from, which
        was ``_since_request`` control steps ago: execution goes on at that index."""
        self._pending = None
        self._delays.append(self._since_request)
        reply["_asked_delay"] = self._asked_delay
        last = len(reply["actions"]) - 1
        self._reply, self._offset, self._step = reply, min(self._since_request, last), 0

    # --- both -------------------------------------------------------------------------------

    def _sent(self, obs: dict[str, Any]) -> dict[str, Any]:
        """The observation as it is sent: a copy, completed now (``complete``)."""
        return self.complete(dict(obs)) if self.complete is not None else dict(obs)

    def _request(self, obs: dict[str, Any]) -> dict[str, Any]:
        """The replanning request: the observation, and in warm mode the unexecuted rest."""
        obs = self._sent(obs)
        if not self.warm_start or self._reply is None:
            return obs
        index = self._offset + self._step
        prev = np.asarray(self._reply["actions"][index:], dtype=np.float32)
        return {**obs, "prev_actions": prev} if len(prev) else obs

    def _emit(self, replanned: bool) -> dict[str, Any]:
        reply = self._reply
        assert reply is not None
        index = self._offset + self._step
        self._step += 1
        out = {k: v for k, v in reply.items() if k not in ("actions", "_asked_delay")}
        out.update(actions=reply["actions"][index], replanned=replanned, chunk_step=index)
        return out

    def reset(self) -> None:
        self._drop_pending()
        self._reply, self._step, self._offset = None, 0, 0
        self._since_request = 0
        self._delays.clear()
        self.policy.reset()

    def get_server_metadata(self) -> dict[str, Any]:
        return self.policy.get_server_metadata()

    def close(self) -> None:
        self._drop_pending()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        self.policy.close()

    def _pool(self) -> ThreadPoolExecutor:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(1, thread_name_prefix="geco-prefetch")
        return self._executor

    def _drop_pending(self) -> None:
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.cancel()
            if not pending.cancelled():
                pending.exception()  # wait for it; its result (or error) is discarded
