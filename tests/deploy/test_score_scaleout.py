"""``geco-score`` over two replicas behind HAProxy while one restarts mid-job: every item in
the output exactly once, in order, the same results as the job scored on one replica alone.

Real processes, as ``benchmarks/serving/score_scaleout.py`` runs them (its HAProxy and
replica helpers): two servers of the toy model (one torch thread each), Debian's HAProxy in
front (health checks on ``/readyz``, a refused request sent to the other replica), and
``geco-score`` as a subprocess. Replica ``r0`` gets SIGTERM once a third of the job is in the
output (no drain command first: its pieces in flight come back ``UNAVAILABLE`` for the items
it had not computed, and new ones are refused until HAProxy's check takes it out), exits, is
started again and rejoins.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from integration.support import json_observation

from benchmarks.serving import score_scaleout as bench

pytestmark = [pytest.mark.deploy, pytest.mark.slow, pytest.mark.timeout(300)]
ITEMS = 3000
#: Every item runs all its steps (τ = 0): a job of a few seconds on the toy model, so the
#: restart lands in its middle.
FLAGS = ["--seed", "3", "--batch", "100", "--tolerance", "0", "--max-steps", "40"]


@pytest.fixture
def replicas(toy_repository: Path, tmp_path: Path) -> Iterator[list[bench.ReplicaProcess]]:
    if bench.haproxy_binary() is None:
        pytest.skip("no haproxy (Debian's package; .ci/run installs it)")
    made = [
        bench.ReplicaProcess(f"r{i}", toy_repository, bench.replica_flags(), tmp_path)
        for i in range(2)
    ]
    try:
        for replica in made:
            replica.start()
        for replica in made:
            replica.wait_ready()
        yield made
    finally:
        for replica in made:
            replica.stop(10)


def test_a_replica_restarting_mid_job_loses_and_repeats_nothing(
    replicas: list[bench.ReplicaProcess], tmp_path: Path
) -> None:
    recording = tmp_path / "job.jsonl"
    recording.write_text("".join(json.dumps(json_observation(i)) + "\n" for i in range(ITEMS)))
    alone = bench.run_score(
        recording,
        tmp_path / "alone.jsonl",
        [replicas[1].url],
        "one",
        [*FLAGS, "--concurrency", "1"],
    )
    assert alone.code == 0, alone.stderr
    lb = bench.start_load_balancer({r.name: r.http_port for r in replicas}, tmp_path)
    try:
        lb.wait_up([r.name for r in replicas])
        run, events = bench.restart_mid_job(
            recording, tmp_path / "lb.jsonl", lb, replicas[0], ITEMS, [*FLAGS, "--concurrency", "4"]
        )
    finally:
        lb.stop()
    report = f"{events}\n{run.stderr[-2000:]}"
    assert run.code == 0, report
    assert "missed" not in events and events["exit_code"] == 0, report
    assert events["sigterm_at_items"] < ITEMS, report  # the job was still running
    assert [r["index"] for r in run.results] == list(range(ITEMS)), report
    assert not any("error" in r for r in run.results), report
    compared = bench.compare(run, alone, ITEMS)
    assert compared.equal_to_float32, f"{compared}\n{report}"
    assert run.summary is not None and alone.summary is not None
    assert run.summary["count"] == alone.summary["count"] == ITEMS, report
    assert run.summary["nfe"] == alone.summary["nfe"], report
