"""The serving benchmark, in one command: overhead, openpi-server, batching, adaptive compute,
footprint — side by side in one run on one machine and the same observations.

1. one client per transport (WebSocket, HTTP msgpack, gRPC unary/stream, OIP gRPC) vs the policy
   in-process, for the bundled state model and a three-camera 224×224 image model;
2. the same policy behind openpi-server's WebSocket server vs ours (stock openpi-client):
   one client, then 4/8/16/32 concurrent clients;
3. throughput and p99 vs concurrent clients with batching off, batch-level and iteration-level;
4. GeCO early exit vs forced K_max vs rectified flow, on observations recorded from Meta-World;
5. server RSS, start-to-ready time, client import time;
6. one robot: the floor, ours over WebSocket / HTTP msgpack / gRPC unary and openpi-server,
   all taking turns in one run;
7. on the wire: bytes and latency of the image model, raw against JPEG and PNG camera images,
   on loopback and through a 50 Mbit/s, 5 ms relay (``wire.py``).

Writes ``results.json``, ``RESULTS.md`` and ``latency_vs_concurrency.png`` to ``--out``.
Usage: ``python -m benchmarks.serving.run [--quick] [--device cpu|cuda] [--out DIR]``;
``--quick`` is the CI smoke test (tiny counts, asserts nothing about speed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.serving import (
    adaptive,
    batching,
    footprint,
    one_robot,
    overhead,
    peer,
    report,
    wire,
)
from benchmarks.serving.common import FULL, QUICK, ROOT, Profile
from benchmarks.serving.models import image_repository, observation, served_policy, state_repository
from benchmarks.serving.run_results import RunInfo, Sections, ServingResults
from benchmarks.serving.servers import Launcher, rss_mb
from geco_server.runtime.allocator import keep_large_buffers


def run(profile: Profile, device: str, threads: int, work: Path) -> Sections:
    torch.set_num_threads(threads)  # the in-process floor runs as the servers do
    malloc_tuned = keep_large_buffers()  # the servers' malloc thresholds: a fair floor
    state_repo, image_repo = state_repository(work), image_repository(work)
    state_name, state_policy = served_policy(state_repo, device)
    image_name, image_policy = served_policy(image_repo, device)
    timings: dict[str, float] = {}

    started = time.perf_counter()  # before any server exists: a quiet machine for the rollouts
    sampler = state_policy.cfg.sampler
    print(f"section 4: served τ {sampler.tolerance} (checkpoint), K_max {sampler.max_steps}")
    adaptive_section = adaptive.measure(profile, state_policy)
    print(f"section 4: GeCO compared with {adaptive_section.matched_rf}")
    timings["adaptive"] = time.perf_counter() - started

    with Launcher(work, threads, device) as launch:
        launch.geco("state-iteration", state_repo, "iteration")
        (state,) = launch.wait()  # alone, so its start-to-ready time is its own
        rss_ready = rss_mb(state.pid)
        launch.geco("image-iteration", image_repo, "iteration")
        launch.openpi("openpi-peer", state_repo / state_name)
        launch.geco("state-none", state_repo, "none")
        launch.geco("state-batch", state_repo, "batch")
        image, theirs, none, batch = launch.wait()

        started = time.perf_counter()
        state_obs, image_obs = observation(state_policy), observation(image_policy)
        overhead_sections = {
            "state": overhead.measure(
                profile, state, state_name, state_policy, state_obs, profile.requests
            ),
            "image": overhead.measure(
                profile, image, image_name, image_policy, image_obs, profile.image_requests
            ),
        }
        timings["overhead"] = time.perf_counter() - started

        started = time.perf_counter()
        one_robot_section = one_robot.measure(
            profile, state, theirs, state_name, state_policy, state_obs
        )
        timings["one_robot"] = time.perf_counter() - started

        started = time.perf_counter()
        peer_section = peer.measure(profile, state, theirs, state_obs)
        timings["openpi"] = time.perf_counter() - started

        started = time.perf_counter()
        modes = {"none": none, "batch": batch, "iteration": state}
        batching_section = batching.measure(profile, modes, state_obs)
        timings["batching"] = time.perf_counter() - started

        started = time.perf_counter()
        wire_obs = wire.observation(image_policy.cfg)
        requests = profile.wire_requests
        wire_section = wire.measure(
            requests, min(profile.block, requests), wire.warmup_calls(profile),
            image.http_port, image.grpc_port, image_name, wire_obs,
        )  # fmt: skip
        timings["wire"] = time.perf_counter() - started

        footprint_section = footprint.FootprintSection(
            server_rss_mb_ready=rss_ready,
            server_rss_mb_after_load=rss_mb(state.pid),
            openpi_server_rss_mb_after_load=rss_mb(theirs.pid),
            start_to_ready_s=round(state.ready_s, 2),
            client=footprint.client_import(3 if profile is QUICK else 7),
        )
    return Sections(
        adaptive=adaptive_section,
        overhead=overhead_sections,
        one_robot=one_robot_section,
        openpi=peer_section,
        batching=batching_section,
        wire=wire_section,
        footprint=footprint_section,
        seconds={k: round(v, 1) for k, v in timings.items()},
        malloc_tuned=malloc_tuned,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI smoke test: tiny counts")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (servers and in-process)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, servers and floor")
    parser.add_argument("--out", default=str(ROOT / "benchmarks/serving/results"))
    args = parser.parse_args()
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: CUDA is not available on this machine")
    profile = QUICK if args.quick else FULL
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="geco-bench-serving-") as work:
        sections = run(profile, args.device, args.threads, Path(work))
    results = ServingResults(
        sections=sections,
        run=RunInfo(
            profile=profile.name,
            device=args.device,
            torch_threads=args.threads,
            malloc_tuned=sections.malloc_tuned,
            cpus=os.cpu_count(),
            python=platform.python_version(),
            torch=torch.__version__,
            load_average_at_end=[round(x, 2) for x in os.getloadavg()],
            wall_s=round(time.perf_counter() - started, 1),
            command=" ".join(["python", "-m", "benchmarks.serving.run", *sys.argv[1:]]),
        ),
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results.to_json(), indent=2) + "\n")
    markdown = report.markdown(results)
    (out / "RESULTS.md").write_text(markdown)
    report.plot(results, out / "latency_vs_concurrency.png")
    print(markdown)


if __name__ == "__main__":
    main()
