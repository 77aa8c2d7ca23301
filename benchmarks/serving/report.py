"""RESULTS.md (tables + the serving targets, met or missed by how much) and the PNG."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from benchmarks.serving import wire
from benchmarks.serving.batching import MODES
from benchmarks.serving.clients import LABELS, TRANSPORTS
from benchmarks.serving.common import LoadSummary
from benchmarks.serving.one_robot import one_robot_section, one_robot_targets
from benchmarks.serving.overhead import OverheadSection
from benchmarks.serving.run_results import ServingResults

TARGET_RATIO = 1.15  # transport p50 / in-process p50, state model
TARGET_IMAGE_ADDED_MS = 2.0  # transport p50 − in-process p50, image model
TARGET_PEER_SPEEDUP = 4.0  # our throughput / openpi-server's at 16 clients
TARGET_CLIENTS = 16


def _overhead_table(section: OverheadSection) -> list[str]:
    rows = [
        "| path | p50 ms | p99 ms | added p50 ms | ratio p50 | ratio p99 |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    floor = section.in_process
    rows.append(f"| {LABELS['in_process']} | {floor.p50_ms} | {floor.p99_ms} | | 1 | 1 |")
    for t in TRANSPORTS:
        s = section.transports[t]
        rows.append(
            f"| {LABELS[t]} | {s.latency.p50_ms} | {s.latency.p99_ms} | {s.added_p50_ms} | "
            f"{s.ratio_p50} | {s.ratio_p99} |"
        )
    return rows


def _clients_at(clients: Iterable[int], n: int) -> int | None:
    """``n`` if it was measured, else the most clients measured (``None``: none were)."""
    measured = sorted(clients)
    if n in measured:
        return n
    return measured[-1] if measured else None


def targets(results: ServingResults) -> list[tuple[str, bool, str]]:
    """(target, met, the measured figures) for each serving target (the TARGET_* above)."""
    s = results.sections
    out = one_robot_targets(s.one_robot) + wire.targets(s.wire)
    state, image = s.overhead["state"], s.overhead["image"]
    for t in ("websocket", "grpc_unary", "grpc_stream"):
        r = state.transports[t].ratio_p50
        out.append(
            (
                f"{t} p50 ≤ {TARGET_RATIO} × in-process (state model)",
                r <= TARGET_RATIO,
                f"{r}× ({state.transports[t].latency.p50_ms} vs {state.in_process.p50_ms} ms)",
            )
        )
        a = image.transports[t].added_p50_ms
        out.append(
            (
                f"{t} added p50 ≤ {TARGET_IMAGE_ADDED_MS} ms (3-camera image model)",
                a <= TARGET_IMAGE_ADDED_MS,
                f"+{a} ms ({image.transports[t].latency.p50_ms} vs {image.in_process.p50_ms} ms)",
            )
        )
    conc = s.openpi.concurrent
    n = _clients_at(conc, TARGET_CLIENTS)
    if n is not None:
        ours, theirs = conc[n].servers["geco_serve"], conc[n].servers["openpi_server"]
        speedup = conc[n].throughput_ratio
        out.append(
            (
                f"throughput ≥ {TARGET_PEER_SPEEDUP} × openpi-server at {n} clients",
                speedup >= TARGET_PEER_SPEEDUP,
                f"{speedup}× ({ours.throughput_rps} vs {theirs.throughput_rps} req/s)",
            )
        )
        out.append(
            (
                f"our p99 < openpi-server's at {n} clients",
                ours.latency.p99_ms < theirs.latency.p99_ms,
                f"{ours.latency.p99_ms} vs {theirs.latency.p99_ms} ms",
            )
        )
    bat = s.batching.by_clients
    n = _clients_at(bat, TARGET_CLIENTS)
    if n is not None:
        it, bl = bat[n]["iteration"], bat[n]["batch"]
        met = it.latency.p99_ms < bl.latency.p99_ms and it.throughput_rps >= bl.throughput_rps
        out.append(
            (
                f"iteration p99 < batch p99 at ≥ throughput, {n} clients",
                met,
                f"p99 {it.latency.p99_ms} vs {bl.latency.p99_ms} ms; "
                f"{it.throughput_rps} vs {bl.throughput_rps} req/s",
            )
        )
    ad = s.adaptive.per_call
    rf = s.adaptive.matched_rf
    g = ad["geco_early_exit"].latency
    for variant in (rf, f"{rf}_sampling_only"):
        v = ad[variant].latency
        out.append(
            (
                f"GeCO early exit faster than {variant} (p50, wall time)",
                g.p50_ms < v.p50_ms,
                f"{g.p50_ms} vs {v.p50_ms} ms",
            )
        )
    return out  # fmt: skip


def markdown(results: ServingResults) -> str:
    run, s = results.run, results.sections
    lines = [
        "# Serving benchmark",
        "",
        f"`{run.command}` — profile **{run.profile}**, device "
        f"{run.device}, {run.cpus} CPUs, torch {run.torch} with "
        f"{run.torch_threads} thread(s) in every server and in the in-process floor "
        f"(both with the servers' malloc thresholds: {run.malloc_tuned}), "
        f"{run.wall_s} s in all; load average at the end {run.load_average_at_end}. "
        "All variants of a table were measured in the same run, taking turns (blocks or "
        "alternating rounds); on a shared, loaded machine the ratios are the figures to read.",
        "",
        "## Targets",
        "",
        "| target | met | measured |",
        "|---|---|---|",
    ]
    lines += [f"| {t} | {'yes' if ok else '**no**'} | {m} |" for t, ok, m in targets(results)]
    for kind, title in (("state", "bundled state model"), ("image", "three 224×224 RGB views")):
        section = s.overhead[kind]
        lines += ["", f"## 1. Overhead vs in-process: {title} (`{section.model}`)", ""]
        lines += _overhead_table(section)
        lines += ["", f"{section.requests} requests per path, one client, same seeds."]
    lines += one_robot_section(s.one_robot)
    op = s.openpi
    lines += ["", "## 2. openpi-server 0.1.0 vs ours (same policy, stock openpi-client)", ""]
    lines += [
        "| clients | server | throughput req/s | p50 ms | p99 ms |",
        "|---:|---|---:|---:|---:|",
    ]
    for v in ("openpi_server", "geco_serve"):
        one = op.one_client[v]
        lines.append(f"| 1 | {v} | | {one.p50_ms} | {one.p99_ms} |")
    for n, row in op.concurrent.items():
        for v in ("openpi_server", "geco_serve"):
            m = row.servers[v]
            lines.append(
                f"| {n} | {v} | {m.throughput_rps} | {m.latency.p50_ms} | {m.latency.p99_ms} |"
            )
    lines += ["", "## 3. Batching: throughput and p99 vs concurrent clients (WebSocket)", ""]
    lines += [
        "| clients | " + " | ".join(f"{m} req/s | {m} p99 ms" for m in MODES) + " |",
        "|---:|" + "---:|" * (2 * len(MODES)),
    ]
    for n, modes in s.batching.by_clients.items():
        cells = " | ".join(f"{modes[m].throughput_rps} | {modes[m].latency.p99_ms}" for m in MODES)
        lines.append(f"| {n} | {cells} |")
    ad = s.adaptive
    lines += [
        "",
        "## 4. Adaptive compute in wall time (in-process, one call at a time)",
        "",
        f"{ad.observations} observations recorded from rollouts of the bundled model on "
        f"{', '.join(ad.tasks)}; K_max {ad.k_max}, τ {ad.tolerance} (read from the "
        f"checkpoint). GeCO's success at this τ: {ad.geco_success or 'no figure'}; it is "
        f"compared with **{ad.matched_rf}**, the fewest RF steps whose success matches it. RF: "
        "the same backbone with a time input, random weights (timing only; success from "
        "`benchmarks/metaworld/RESULTS.md`); as served it adds one field evaluation for its OOD "
        "proxy.",
        "",
        "| variant | p50 ms | p99 ms | mean ms | field evals / call | Meta-World success |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, call in ad.per_call.items():
        success = "" if call.success_metaworld is None else call.success_metaworld
        lines.append(
            f"| {name} | {call.latency.p50_ms} | {call.latency.p99_ms} | {call.latency.mean_ms} | "
            f"{call.mean_field_evals} | {success} |"
        )
    lines += ["", "| batched call over all observations | rows evaluated | Σ NFE | ms |"]
    lines += ["|---|---:|---:|---:|"]
    for name, b in ad.batched.items():
        lines.append(f"| {name} (batch {b.batch}) | {b.rows_evaluated} | {b.sum_nfe} | {b.ms} |")
    fp = s.footprint
    client = fp.client
    lines += [
        "",
        "## 5. Footprint",
        "",
        "| measurement | value |",
        "|---|---:|",
        f"| server RSS, bundled model, after warm-up (ready) | {fp.server_rss_mb_ready} MiB |",
        f"| server RSS after the load sections | {fp.server_rss_mb_after_load} MiB |",
        f"| openpi-server RSS (same policy) after load | "
        f"{fp.openpi_server_rss_mb_after_load} MiB |",
        f"| start-to-ready (process start → `/readyz` 200) | {fp.start_to_ready_s} s |",
        f"| `import geco_client` (wall, minus bare interpreter) | {client.import_ms} ms |",
        f"| `-X importtime` cumulative `geco_client` | {client.importtime_cumulative_ms} ms |",
        f"| client imports torch | {client.imports_torch} |",
    ]
    lines += ["", *wire.markdown(s.wire)]
    lines += ["", f"Section wall times (s): {s.seconds}."]
    return "\n".join(lines) + "\n"


def plot(results: ServingResults, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_p99, ax_rps) = plt.subplots(1, 2, figsize=(10, 4))
    series: dict[str, dict[int, LoadSummary]] = {}
    for n, modes in results.sections.batching.by_clients.items():
        for m in MODES:
            series.setdefault(f"ours, batching {m}", {})[n] = modes[m]
    for n, row in results.sections.openpi.concurrent.items():
        series.setdefault("openpi-server 0.1.0", {})[n] = row.servers["openpi_server"]
    for label, points in series.items():
        xs = sorted(points)
        ax_p99.plot(xs, [points[x].latency.p99_ms for x in xs], marker="o", label=label)
        ax_rps.plot(xs, [points[x].throughput_rps for x in xs], marker="o", label=label)
    for ax, ylabel in ((ax_p99, "p99 latency (ms)"), (ax_rps, "throughput (req/s)")):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("concurrent clients")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    ax_p99.set_yscale("log")
    ax_rps.legend(fontsize=8)
    fig.suptitle("WebSocket, bundled model: latency and throughput vs concurrency")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
