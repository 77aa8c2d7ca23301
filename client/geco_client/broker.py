"""``ActionChunkBroker``: one action per control step from the last planned chunk.

The server plans a chunk of ``horizon`` actions; the robot executes ``replan_steps`` of them
(the model's ``steps_per_call`` by default) and asks again. With ``prefetch=True`` the next
chunk is requested ``prefetch_lead`` control steps before the switch, from that step's
observation, on a background thread, so a robot whose control period is shorter than the round
trip never waits; since that chunk was planned ``prefetch_lead`` steps earlier, its first
``prefetch_lead`` actions are already in the past and execution starts at index
``prefetch_lead``.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from geco_client.policy import BasePolicy

__all__ = ["ActionChunkBroker"]


class ActionChunkBroker(BasePolicy):
    """Wraps a chunk policy; ``infer`` returns ``actions`` of shape ``[action_dim]`` plus the
    chunk's reply fields (``nfe``, ``ood``, …), ``replanned`` (whether this step planned a
    new chunk) and ``chunk_step`` (the index of this action in its chunk)."""

    def __init__(
        self,
        policy: BasePolicy,
        replan_steps: int | None = None,
        *,
        prefetch: bool = False,
        prefetch_lead: int = 1,
    ) -> None:
        action = policy.get_server_metadata().get("action_spec") or {}
        if replan_steps is None:
            replan_steps = action.get("steps_per_call")
            if replan_steps is None:
                raise ValueError("replan_steps is needed: the policy's metadata has none")
        horizon = action.get("horizon")
        if replan_steps < 1 or (horizon is not None and replan_steps > horizon):
            raise ValueError(f"replan_steps must lie in [1, horizon={horizon}], got {replan_steps}")
        if prefetch and not 1 <= prefetch_lead <= replan_steps:
            raise ValueError(f"prefetch_lead must lie in [1, {replan_steps}], got {prefetch_lead}")
        if prefetch and horizon is not None and prefetch_lead + replan_steps > horizon:
            raise ValueError(
                f"prefetch_lead + replan_steps must be <= horizon={horizon}, "
                f"got {prefetch_lead} + {replan_steps}"
            )
        self.policy = policy
        self.replan_steps = int(replan_steps)
        self.prefetch = prefetch
        self.prefetch_lead = prefetch_lead
        self._executor: ThreadPoolExecutor | None = None
        self._pending: Future[dict[str, Any]] | None = None
        self._reply: dict[str, Any] | None = None
        self._offset = 0  # index in the chunk of the first action executed
        self._step = 0  # actions of this chunk executed so far

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        replanned = False
        if self._reply is None or self._step >= self.replan_steps:
            if self._pending is not None:
                pending, self._pending = self._pending, None
                self._reply, self._offset = pending.result(), self.prefetch_lead
            else:
                self._reply, self._offset = self.policy.infer(obs), 0
            self._step, replanned = 0, True
        elif self.prefetch and self._step == self.replan_steps - self.prefetch_lead:
            self._pending = self._pool().submit(self.policy.infer, dict(obs))
        reply = self._reply
        index = self._offset + self._step
        self._step += 1
        out = {k: v for k, v in reply.items() if k != "actions"}
        out.update(actions=reply["actions"][index], replanned=replanned, chunk_step=index)
        return out

    def reset(self) -> None:
        self._drop_pending()
        self._reply, self._step, self._offset = None, 0, 0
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
