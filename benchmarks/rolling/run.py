#!/usr/bin/env python3
"""A rolling restart that loses nothing: three replicas behind HAProxy, 16 robots, one replica
at a time SIGTERMed (unready, drained, exit 0) and started again (rolling.py says how).

    .venv/bin/python -m benchmarks.rolling.run                 # containers of geco-serve:latest
    .venv/bin/python -m benchmarks.rolling.run --mode process  # server processes instead
    .venv/bin/python -m benchmarks.rolling.run --quick         # the short version
    .venv/bin/python -m benchmarks.rolling.run --health-check-only --lame-duck-s 1 --runs 5

Writes ``results/rolling-<mode>.json`` and ``.md`` (the table) beside this file and prints
the table: requests sent / answered / lost / client-visible errors by transport, reconnects,
p50/p99 in steady state and during the roll, and each replica's timings; HAProxy's 5xx,
retries and redispatches. With ``--runs N`` the whole benchmark runs N times (fresh replicas
and balancer each time): one table per run, then a table of the runs. Exits 1 when a request
was lost, a client saw an error, HAProxy answered a 5xx, or a replica did not exit 0.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

from benchmarks.rolling import rolling
from deploy.image.engine import Engine, find_engine

HERE = Path(__file__).resolve().parent

CLIENTS = {"ws": 4, "http": 4, "grpc": 4, "openpi": 4}


def table(result: rolling.RollResult, command: str) -> str:
    rows = result.by_transport()

    def ms(x: float) -> str:
        return "–" if math.isnan(x) else f"{x:.1f}"

    lines = [
        f"`{command}` — {result.replicas} replicas ({result.mode}), "
        f"{sum(result.clients.values())} robots, HAProxy in front; each replica "
        + (
            "taken out of rotation (HAProxy drain), then SIGTERM"
            if result.out_of_rotation_first
            else "SIGTERMed while in rotation (its /readyz check takes it out)"
        ),
        "",
        "| transport | robots | sent | answered | lost | errors | reconnects | p50 steady ms | "
        "p99 steady ms | p50 roll ms | p99 roll ms |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    total = {"sent": 0, "answered": 0, "lost": 0, "errors": 0, "reconnects": 0}
    for transport, row in rows.items():
        for key, value in (("sent", row.sent), ("answered", row.answered), ("lost", row.lost),
                           ("errors", row.errors), ("reconnects", row.reconnects)):  # fmt: skip
            total[key] += value
        lines.append(
            f"| {transport} | {row.clients} | {row.sent} | {row.answered} | "
            f"{row.lost} | {row.errors} | {row.reconnects} | "
            f"{ms(row.steady.p50_ms)} | {ms(row.steady.p99_ms)} | "
            f"{ms(row.during_roll.p50_ms)} | {ms(row.during_roll.p99_ms)} |"
        )
    lines.append(
        f"| **all** | {sum(result.clients.values())} | {total['sent']} | {total['answered']} | "
        f"{total['lost']} | {total['errors']} | {total['reconnects']} | | | | |"
    )
    lines += [
        "",
        "| replica | SIGTERM at s | exit | SIGTERM → exit s | SIGTERM → LB down s | "
        "start → ready s | start → LB up s |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for step in result.steps:
        down = "–" if step.lb_down_s is None else f"{step.lb_down_s:.2f}"
        lines.append(
            f"| {step.replica} | {step.sigterm_at:.1f} | {step.exit_code} | {step.stopped_s:.2f} "
            f"| {down} | {step.ready_s:.2f} | {step.back_s:.2f} |"
        )
    lb = result.lb
    lines += [
        "",
        f"HAProxy: {lb['frontend_5xx']} 5xx to clients, {lb['server_5xx']} 5xx from replicas "
        f"(retried), {lb['retries']} retries, {lb['redispatches']} redispatches.",
    ]
    for transport, row in rows.items():
        if row.error_examples:
            lines.append(f"- {transport} errors: {'; '.join(row.error_examples)}")
    if result.fatal:
        lines.append(f"- robots that died: {result.fatal}")
    return "\n".join(lines)


def failures(result: rolling.RollResult) -> list[str]:
    out = []
    for transport, row in result.by_transport().items():
        if row.lost or row.errors:
            out.append(f"{transport}: {row.lost} lost, {row.errors} errors")
    if result.lb["frontend_5xx"]:
        out.append(f"HAProxy answered {result.lb['frontend_5xx']} 5xx")
    out += [f"{s.replica} exited {s.exit_code}" for s in result.steps if s.exit_code != 0]
    out += result.fatal
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mode", choices=("auto", "container", "process"), default="auto")
    parser.add_argument("--replicas", type=int, default=3)
    parser.add_argument("--clients-per-transport", type=int, default=4)
    parser.add_argument("--steady-s", type=float, default=15.0, help="steady load before/after")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="each robot's control rate")
    parser.add_argument("--image", default="geco-serve:latest")
    parser.add_argument("--build", action="store_true", help="make image first")
    parser.add_argument("--quick", action="store_true", help="steady 4 s, 2 robots a transport")
    parser.add_argument("--output", type=Path, default=HERE / "results")
    parser.add_argument(
        "--health-check-only",
        action="store_true",
        help="SIGTERM with the replica still in rotation: only its failing /readyz check "
        "takes it out (no Kubernetes-style out-of-rotation step before SIGTERM)",
    )
    parser.add_argument(
        "--lame-duck-s", type=float, default=0.0,
        help="the replicas' --lame-duck-s: unready but serving this long after SIGTERM",
    )  # fmt: skip
    parser.add_argument("--runs", type=int, default=1, help="run the benchmark this many times")
    args = parser.parse_args(argv)
    if args.quick:
        args.steady_s, args.clients_per_transport = 4.0, 2
    command = "python -m benchmarks.rolling.run " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )

    engine = find_engine() if args.mode in ("auto", "container") else None
    mode = "container" if engine is not None else "process"
    if args.mode == "container" and engine is None:
        print("no container engine answers here", file=sys.stderr)
        return 2
    if engine is not None and (args.build or not engine.image_exists(args.image)):
        build = HERE.parents[1] / "deploy" / "image" / "build.py"
        subprocess.run([sys.executable, str(build)], check=True)
    results = []
    texts = []
    for run in range(args.runs):
        result, text = one_run(args, engine, mode, command)
        results.append(result)
        texts.append(f"### Run {run + 1} of {args.runs}\n\n{text}" if args.runs > 1 else text)
        print(texts[-1], flush=True)
    text = "\n\n".join(texts)
    if args.runs > 1:
        text = runs_table(results, command) + "\n\n" + text
        print(runs_table(results, command))
    args.output.mkdir(parents=True, exist_ok=True)
    stem = f"rolling-{mode}{'-health-check-only' if args.health_check_only else ''}"
    stem += f"-lame-duck-{args.lame_duck_s:g}s" if args.lame_duck_s else ""
    stem += "-quick" if args.quick else ""
    (args.output / f"{stem}.md").write_text(text + "\n")
    summary = [
        {
            "command": command,
            "mode": mode,
            "by_transport": {t: asdict(r) for t, r in result.by_transport().items()},
            "steps": [asdict(s) for s in result.steps],
            "haproxy": result.lb,
            "fatal": result.fatal,
            "failures": failures(result),
        }
        for result in results
    ]
    out = summary[0] if args.runs == 1 else {"command": command, "runs": summary}
    (args.output / f"{stem}.json").write_text(json.dumps(out, indent=2, default=str) + "\n")
    problems = [p for result in results for p in failures(result)]
    if problems:
        print("NOT lossless: " + "; ".join(problems), file=sys.stderr)
        return 1
    return 0


def runs_table(results: list[rolling.RollResult], command: str) -> str:
    """One line per run: lost / sent by transport, replicas' exits, HAProxy's 5xx."""
    transports = list(results[0].by_transport())
    lines = [
        f"`{command}` — {len(results)} runs; lost / sent by transport",
        "",
        "| run | " + " | ".join(transports) + " | all lost | errors | exits | "
        "SIGTERM → LB down s (max) | HAProxy 5xx |",
        "|---" + "|---:" * (len(transports) + 5) + "|",
    ]
    for i, result in enumerate(results, 1):
        rows = result.by_transport()
        downs = [s.lb_down_s for s in result.steps if s.lb_down_s is not None]
        lines.append(
            f"| {i} | "
            + " | ".join(f"{rows[t].lost} / {rows[t].sent}" for t in transports)
            + f" | {sum(r.lost for r in rows.values())}"
            + f" | {sum(r.errors for r in rows.values())}"
            + f" | {' '.join(str(s.exit_code) for s in result.steps)}"
            + (f" | {max(downs):.2f}" if downs else " | –")
            + f" | {result.lb['frontend_5xx']} |"
        )
    return "\n".join(lines)


def one_run(
    args: argparse.Namespace, engine: Engine | None, mode: str, command: str
) -> tuple[rolling.RollResult, str]:
    clients = {t: args.clients_per_transport for t in CLIENTS}
    period = 1.0 / args.rate_hz if args.rate_hz > 0 else 0.0
    flags = ["--lame-duck-s", f"{args.lame_duck_s:g}"] if args.lame_duck_s else []

    with tempfile.TemporaryDirectory(prefix="geco-rolling-") as tmp:
        workdir = Path(tmp)
        replicas = rolling.make_replicas(
            mode,
            args.replicas,
            workdir,
            engine,
            args.image,
            flags,
        )
        lb = None
        five_xx: list[str] = []
        try:
            for replica in replicas:
                replica.start()
            for replica in replicas:
                replica.wait_ready()
            lb = rolling.start_load_balancer(replicas, workdir)
            rolling.wait_until(
                lambda: all(lb.is_up(r.name) for r in replicas), 30, "haproxy has every replica"
            )
            started = time.monotonic()
            result = rolling.roll(
                replicas, lb, clients, args.steady_s, period, mode,
                out_of_rotation_first=not args.health_check_only,
            )  # fmt: skip
            print(f"rolled in {time.monotonic() - started:.0f} s")
        finally:
            if lb is not None:
                lb.stop()
                # HAProxy's own log lines of the answers it gave with a 5xx status
                five_xx = [line for line in lb.log().splitlines() if re.search(r"\s5\d\d\s", line)][
                    :10
                ]
            for replica in replicas:
                replica.remove()

    text = table(result, command)
    if five_xx:
        text += "\n\nHAProxy's 5xx log lines:\n\n" + "\n".join(f"    {x}" for x in five_xx)
    return result, text


if __name__ == "__main__":
    sys.exit(main())
