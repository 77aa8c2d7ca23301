"""Keep Python's full garbage collections short once the server has started.

A full (generation-2) collection traverses every tracked object and holds the GIL while it
does. After start-up that is some 200,000 objects (torch, FastAPI, gRPC, the models' modules),
and a collection took 96–123 ms here. Whichever thread triggers it (a scoring upload's
preparing thread, typically: it allocates the most), the model's worker waits for the GIL
that long: one step of a scoring job, or a robot's call, stalls by 100 ms.

``freeze_startup_heap`` collects once and then moves every object alive into the permanent
generation (``gc.freeze``), which collections skip. What start-up built lives as long as the
process, so nothing is lost; later collections traverse only what requests made since (a full
one took 9 ms, measured the same way). Call it when start-up is over, before the listeners open.
"""

from __future__ import annotations

import gc
import logging

log = logging.getLogger(__name__)


def freeze_startup_heap() -> int:
    """Collect, then exempt every object alive now from later collections; how many."""
    gc.collect()
    gc.freeze()
    frozen = gc.get_freeze_count()
    log.debug("%d start-up objects exempted from garbage collection", frozen)
    return frozen
