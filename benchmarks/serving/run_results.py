"""What ``run.py`` measures and writes as ``results.json``: every section's typed results."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from benchmarks.serving.adaptive import AdaptiveSection
from benchmarks.serving.batching import BatchingSection
from benchmarks.serving.footprint import FootprintSection
from benchmarks.serving.one_robot import OneRobotSection
from benchmarks.serving.overhead import OverheadSection
from benchmarks.serving.peer import PeerSection
from benchmarks.serving.wire import WireSection


@dataclass(frozen=True)
class RunInfo:
    """How the run was made: profile, device, threads, the machine and the command."""

    profile: str
    device: str
    torch_threads: int
    malloc_tuned: bool
    cpus: int | None
    python: str
    torch: str
    load_average_at_end: list[float]
    wall_s: float
    command: str

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Sections:
    """Every section of one run (``overhead`` by model: ``state``, ``image``), each section's
    wall seconds and whether this process had the servers' malloc thresholds."""

    adaptive: AdaptiveSection
    overhead: dict[str, OverheadSection]
    one_robot: OneRobotSection
    openpi: PeerSection
    batching: BatchingSection
    wire: WireSection
    footprint: FootprintSection
    seconds: dict[str, float]
    malloc_tuned: bool


@dataclass(frozen=True)
class ServingResults:
    """``results.json``: the sections and how the run was made."""

    sections: Sections
    run: RunInfo

    def to_json(self) -> dict[str, Any]:
        s = self.sections
        return {
            "adaptive": s.adaptive.to_json(),
            "overhead": {kind: section.to_json() for kind, section in s.overhead.items()},
            "one_robot": s.one_robot.to_json(),
            "openpi": s.openpi.to_json(),
            "batching": s.batching.to_json(),
            "wire": s.wire.to_json(),
            "footprint": s.footprint.to_json(),
            "seconds": s.seconds,
            "run": self.run.to_json(),
        }
