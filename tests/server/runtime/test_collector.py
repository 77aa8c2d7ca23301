"""``freeze_startup_heap``: what is alive at start-up is exempt from later collections, so a
full collection traverses only what requests made since."""

from __future__ import annotations

import gc

from geco_server.runtime.collector import freeze_startup_heap


def test_the_start_up_heap_leaves_the_collector_s_generations() -> None:
    kept = [[i] for i in range(10_000)]  # tracked objects alive "at start-up"
    try:
        frozen = freeze_startup_heap()
        assert frozen == gc.get_freeze_count() >= len(kept)
        tracked = {id(o) for generation in range(3) for o in gc.get_objects(generation)}
        assert id(kept[0]) not in tracked and id(kept[-1]) not in tracked
        made_later = [0]
        assert any(o is made_later for o in gc.get_objects(0))  # new objects are still collected
    finally:
        gc.unfreeze()
