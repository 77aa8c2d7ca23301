"""Section 5: server resident memory, start-to-ready time, client import time.

RSS is read from ``/proc/<pid>/status`` (VmRSS) of the server process serving the bundled
model, right after it turned ready (warm-up done) and again after the load sections.
Start-to-ready is process start to the first 200 from ``/readyz``. Client import time is the
wall time of ``python -c "import geco_client"`` minus that of ``python -c "pass"`` (median of
several runs), plus ``-X importtime``'s own cumulative figure for ``geco_client``, and whether
torch got imported (it must not).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from typing import Any


def _wall(code: str, runs: int) -> float:
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
        times.append(time.perf_counter() - started)
    return statistics.median(times)


@dataclass(frozen=True)
class ClientImport:
    """``import geco_client``: wall ms over a bare interpreter (median of ``runs``),
    ``-X importtime``'s cumulative ms, and whether torch came with it."""

    import_ms: float
    importtime_cumulative_ms: float
    imports_torch: bool
    runs: int

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def client_import(runs: int = 5) -> ClientImport:
    baseline = _wall("pass", runs)
    wall = _wall("import geco_client", runs)
    code = "import sys, geco_client; print('torch' in sys.modules)"
    probe = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", code],
        capture_output=True, text=True, check=True, timeout=60,
    )  # fmt: skip
    cumulative_us = 0
    for line in probe.stderr.splitlines():  # "import time: self [us] | cumulative | name"
        parts = [p.strip() for p in line.removeprefix("import time:").split("|")]
        if len(parts) == 3 and parts[2] == "geco_client":
            cumulative_us = int(parts[1])
    return ClientImport(
        import_ms=round((wall - baseline) * 1e3, 1),
        importtime_cumulative_ms=round(cumulative_us / 1e3, 1),
        imports_torch=probe.stdout.strip() == "True",
        runs=runs,
    )


@dataclass(frozen=True)
class FootprintSection:
    """Section 5: our server's RSS (MiB) when ready and after the load sections,
    openpi-server's after them, our start-to-ready seconds, the client's import."""

    server_rss_mb_ready: float
    server_rss_mb_after_load: float
    openpi_server_rss_mb_after_load: float
    start_to_ready_s: float
    client: ClientImport

    def to_json(self) -> dict[str, Any]:
        return asdict(self)
