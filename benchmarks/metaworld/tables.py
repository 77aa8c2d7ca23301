"""Markdown tables of the Meta-World benchmark (the paper's Tables 1, 5, 6 and 8)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

Summary = Mapping[str, Any]  # a geco.sim.evaluate summary, kept as it comes


@dataclass(frozen=True)
class Timing:
    """One stage's wall time, and its throughput where the stage has one."""

    seconds: float
    rate: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"seconds": self.seconds} | ({} if self.rate is None else {"rate": self.rate})


def _short(task: str) -> str:
    return task.removesuffix("-v3")


def per_task_table(rows: Sequence[tuple[str, Summary]], first: str = "method") -> str:
    """One row per (label, summary): per-task success, average success, mean NFE per call."""
    tasks = list(rows[0][1]["per_task"])
    head = f"| {first} | " + " | ".join(_short(t) for t in tasks) + " | **avg** | mean NFE |"
    lines = [head, "|---|" + "---:|" * (len(tasks) + 2)]
    for label, summary in rows:
        cells = [f"{summary['per_task'][t]['success']:.2f}" for t in tasks]
        mean = summary["mean"]
        lines.append(
            f"| {label} | " + " | ".join(cells) + f" | **{mean['success']:.3f}** | "
            f"{mean['mean_nfe']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def tau_table(rows: Sequence[tuple[float, Summary]], chosen: float) -> str:
    lines = ["| τ | avg success | mean NFE | converged calls |", "|---:|---:|---:|---:|"]
    for tau, summary in rows:
        mark = " ← τ*" if tau == chosen else ""
        mean = summary["mean"]
        conv = mean.get("converged_fraction")
        conv_cell = "" if conv is None else f"{conv:.2f}"
        lines.append(
            f"| {tau:g}{mark} | {mean['success']:.3f} | {mean['mean_nfe']:.2f} | {conv_cell} |"
        )
    return "\n".join(lines) + "\n"


def timings_table(timings: Mapping[str, Timing]) -> str:
    lines = ["| stage | seconds | rate |", "|---|---:|---|"]
    for stage, t in timings.items():
        lines.append(f"| {stage} | {t.seconds:.1f} | {t.rate or ''} |")
    return "\n".join(lines) + "\n"
