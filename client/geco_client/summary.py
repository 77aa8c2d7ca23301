"""The summary of a scoring run: what ``POST /v1/models/{m}/score`` ends its answer with, and
what ``geco-score`` computes itself over the many requests of a dataset folder.

``summarize(results)``: ``count``, ``errors``, NFE mean/p50/p90/p99/max, the converged and OOD
rates, the OOD score's mean/p50/p99 and histogram, and, when results carry ``episode_index``,
``episodes``: one row per episode (:func:`episode_table`), with ``detector_stop_call`` where the
model carries a calibrated episode-level test (:func:`episode_stop_call`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

HISTOGRAM_EDGES = (0.0, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4, 12.8, float("inf"))

#: The hook for an episode-level OOD detector: given one episode's OOD scores in frame order
#: and its prompt, the 0-based call at which it would stop the episode, or None. When one is
#: given, :func:`episode_table` adds the column ``detector_stop_call``.
StopCall = Callable[[Sequence[float], "str | None"], "int | None"]


def episode_stop_call(spec: Mapping[str, Any] | None) -> StopCall | None:
    """The hook for a model's calibrated episode-level test (its metadata's ``ood.episode``,
    ``geco_client.episode``), or None when it has none. Recorded frames are scored without warm
    starts, so frame 0 counts as an episode's first call (kind ``first``) and every later frame
    as a cold replan (``cold``); a model without ``cold`` statistics judges the first frame
    only. The test is calibrated on replanning every ``steps_per_call`` control steps, so on
    frames recorded at another rate its stop call is indicative, not held to the calibrated
    false-alarm rate."""
    if not spec:
        return None
    try:
        from geco_client.episode import Call, EpisodeTest, first_alarm

        test = EpisodeTest.from_wire(spec)
    except (ImportError, KeyError, TypeError, ValueError):
        return None  # a test this client cannot read: the column is left out

    def stop_call(scores: Sequence[float], prompt: str | None) -> int | None:
        calls = [
            Call(float(s), "first" if j == 0 else "cold", prompt) for j, s in enumerate(scores)
        ]
        return first_alarm(calls, test)

    return stop_call


def summarize(
    results: Sequence[dict[str, Any]],
    stop_call: StopCall | None = None,
    prompts: Mapping[int, str] | None = None,
) -> dict[str, Any]:
    good = [r for r in results if "error" not in r]
    summary: dict[str, Any] = {"count": len(results), "errors": len(results) - len(good)}
    if not good:
        return summary
    nfe = np.array([r["nfe"] for r in good], dtype=np.float64)
    scores = np.array([r["ood_score"] for r in good], dtype=np.float64)
    counts, _ = np.histogram(scores, bins=np.array(HISTOGRAM_EDGES))
    summary |= {
        "nfe": {
            "mean": float(nfe.mean()),
            "p50": float(np.percentile(nfe, 50)),
            "p90": float(np.percentile(nfe, 90)),
            "p99": float(np.percentile(nfe, 99)),
            "max": int(nfe.max()),
        },
        "converged_rate": float(np.mean([r["converged"] for r in good])),
        "ood_rate": float(np.mean([r["ood"] for r in good])),
        "ood_score": {
            "mean": float(scores.mean()),
            "p50": float(np.percentile(scores, 50)),
            "p99": float(np.percentile(scores, 99)),
            "histogram": {
                "edges": [e if np.isfinite(e) else None for e in HISTOGRAM_EDGES],
                "counts": counts.tolist(),
            },
        },
    }
    if any("episode_index" in r for r in results):
        summary["episodes"] = episode_table(results, stop_call, prompts)
    return summary


def episode_table(
    results: Sequence[dict[str, Any]],
    stop_call: StopCall | None = None,
    prompts: Mapping[int, str] | None = None,
) -> list[dict[str, Any]]:
    """Per ``episode_index``, in index order: ``frames``, ``errors``, ``ood_score_max``,
    ``ood_score_mean``, ``nfe_mean``, ``ood_rate``, the score statistics over the frames that
    were scored; with a ``stop_call`` hook also ``detector_stop_call`` (the episode's prompt
    from ``prompts``, by episode index)."""
    episodes: dict[int, list[dict[str, Any]]] = {}
    for result in results:
        if "episode_index" in result:
            episodes.setdefault(int(result["episode_index"]), []).append(result)
    table = []
    for index in sorted(episodes):
        rows = episodes[index]
        good = sorted((r for r in rows if "error" not in r), key=lambda r: r.get("frame_index", 0))
        row: dict[str, Any] = {"episode_index": index, "frames": len(rows)}
        row["errors"] = len(rows) - len(good)
        if good:
            scores = [float(r["ood_score"]) for r in good]
            row |= {
                "ood_score_max": max(scores),
                "ood_score_mean": float(np.mean(scores)),
                "nfe_mean": float(np.mean([r["nfe"] for r in good])),
                "ood_rate": float(np.mean([r["ood"] for r in good])),
            }
            if stop_call is not None:
                row["detector_stop_call"] = stop_call(scores, (prompts or {}).get(index))
        table.append(row)
    return table
