"""uvicorn's WebSocket protocol without a pause/resume of the socket around every message.

uvicorn stops reading a WebSocket after each complete message until the app has taken it
(``pause_reading``), then starts again (``resume_reading``): two ``epoll_ctl`` calls per
request, each of which releases the GIL and waits to get it back from the model's worker
thread — measured as ~10 % of the event loop's time with 16 clients. A lock-step client (what
openpi's protocol is) never has a second message in flight, so :class:`LockstepWebSocketProtocol`
pauses only when a message arrives while an earlier one is still waiting for the app; a client
that pipelines is throttled exactly as before, one message later.
"""

from __future__ import annotations

from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

#: Messages that may wait for the app before reading pauses (uvicorn's own value is 0).
BACKLOG = 1


class LockstepWebSocketProtocol(WebSocketsSansIOProtocol):
    def send_receive_event_to_app(self) -> None:
        if self.read_paused or self.queue.qsize() >= BACKLOG:
            super().send_receive_event_to_app()  # pauses reading, as uvicorn does
            return
        self.read_paused = True  # tells the parent not to pause for this one message
        try:
            super().send_receive_event_to_app()
        finally:
            self.read_paused = False
