"""``geco-score``: batch offline scoring of a recorded file on servers' ``/score`` route.

    geco-score episodes.npz --server http://127.0.0.1:8000 --output results.csv
    geco-score my_lerobot_dataset/ --output scores.parquet
    geco-score big.jsonl --server http://a:8000,http://b:8000 --output out.jsonl [--resume]

The input (``.jsonl``/``.ndjson``: one observation per line; ``.msgpack``: a list of
observations or a map of arrays with leading dimension N; ``.npz``: arrays with leading
dimension N; ``.parquet``: one observation per row, such as a LeRobot data file, sent with its
dataset's task texts; a LeRobot dataset folder, read here: the model's state, cameras and
prompt, ``geco_client.lerobot``) is cut into pieces of ``--batch`` items, ``--concurrency``
of them in flight at once, spread over the ``--server`` URLs (one may be a load balancer).
The servers' JSON-lines answers are read as they stream, one line per item (``index``,
``nfe``, ``ood_score``, ``ood``, ``converged``, or ``error``; ``episode_index`` and
``frame_index`` where the items carry them, as LeRobot data does), with a progress bar on
stderr; the items go to ``--output`` (``.csv``, ``.jsonl`` or ``.parquet``) in input order,
and the summary over all of them (``geco_client.summary``, as the server computes its own;
an ``episodes`` table where items carry an episode) is printed as JSON.

A piece whose replica refuses it, goes away or restarts mid-answer is sent again, from its
first item not yet answered, to another URL where there is one (``geco_client.score_pool``):
every item is scored into the output exactly once. An interrupted job leaves the output a
valid prefix; ``--resume`` continues it without scoring again what it holds. Exit status 0,
1 when some item failed, 2 on a usage or server error, 130 when interrupted.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from geco_client import msgpack_numpy
from geco_client.errors import ClientError
from geco_client.lerobot.mapping import KeyMapping
from geco_client.score_input import (
    CONTENT_TYPES,
    PARQUET,
    DatasetInput,
    ScoreInput,
    dataset_tasks,
    read_input,
)
from geco_client.score_output import CSV_FIELDS, OUTPUTS, open_output
from geco_client.score_pool import Replicas, ScorePool
from geco_client.score_session import ScoreSession
from geco_client.summary import episode_stop_call, summarize

__all__ = [
    "CONTENT_TYPES", "CSV_FIELDS", "DEFAULT_BATCH", "DEFAULT_CONCURRENCY", "OUTPUTS", "PARQUET",
    "ScoreJob", "ScoreOptions", "ScoreSession", "count_items", "dataset_tasks", "main",
    "score_dataset", "score_file", "server_urls",
]  # fmt: skip

DEFAULT_SERVER = "http://127.0.0.1:8000"
#: Pieces in flight: two per replica for two replicas, so each has its next piece's body read
#: and decoded while it computes the current one. Against one compute-bound replica more in
#: flight neither gains nor costs (benchmarks/serving/score_scaleout.py).
DEFAULT_CONCURRENCY = 4
#: Items per request: enough to fill the server's batches, few enough to spread a job.
DEFAULT_BATCH = 256
#: How long a piece keeps trying (no item answered) before the job fails.
DEFAULT_RETRY_FOR_S = 60.0


def count_items(path: Path, data: bytes) -> int | None:
    """How many observations the file holds (for the progress bar); None if unreadable."""
    suffix = path.suffix.lower()
    try:
        if suffix in (".jsonl", ".ndjson"):
            return sum(1 for line in data.splitlines() if line.strip())
        if suffix == ".msgpack":
            value = msgpack_numpy.unpackb(data)
            if isinstance(value, list):
                return len(value)
            first = next(iter(value.values())) if isinstance(value, dict) and value else None
            return len(first) if first is not None else None
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            return int(pq.ParquetFile(io.BytesIO(data)).metadata.num_rows)
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            return len(archive[archive.files[0]]) if archive.files else None
    except (ValueError, TypeError, OSError, EOFError, ImportError, zipfile.BadZipFile):
        return None  # the server says what is wrong with it


def server_urls(values: str | Sequence[str]) -> list[str]:
    """``--server`` values (each one URL or a comma list) as a list of URLs."""
    values = [values] if isinstance(values, str) else values
    urls = [url.strip() for value in values for url in value.split(",") if url.strip()]
    if not urls:
        raise ValueError("--server needs at least one http(s):// URL")
    return urls


@dataclass(frozen=True)
class ScoreOptions:
    """How a job is scored: the model (None: the server's default), the key, each line's
    wait, the parameters every item gets (item i gets ``seed + i``), and how it is sent."""

    model: str | None = None
    api_key: str | None = None
    timeout: float = 60.0
    seed: int | None = None
    max_steps: int | None = None
    tolerance: float | None = None
    ca_file: str | None = None
    concurrency: int = DEFAULT_CONCURRENCY
    batch: int = DEFAULT_BATCH
    retry_for: float = DEFAULT_RETRY_FOR_S

    def __post_init__(self) -> None:
        for name in ("concurrency", "batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be ≥ 1, got {getattr(self, name)}")


class ScoreJob:
    """One job: :meth:`lines` are its result lines from item ``len(done)`` on, in item order,
    then ``{"summary": …}`` over ``done`` and them; :attr:`pool` says how often a request
    was sent again."""

    def __init__(
        self,
        servers: str | Sequence[str],
        source: ScoreInput,
        options: ScoreOptions = ScoreOptions(),
        done: Sequence[dict[str, Any]] = (),
    ) -> None:
        urls = server_urls(servers)
        o = self.options = options
        models = {ScoreSession(url, o.model, o.api_key, o.timeout, o.ca_file).model for url in urls}
        if len(models) > 1:
            raise ValueError(f"the --server URLs name different models: {sorted(map(str, models))}")
        self._model = models.pop()
        self.source, self.done = source, list(done)
        self.pool = ScorePool(Replicas(urls), self._session, o.concurrency, o.retry_for)

    def _session(self, url: str) -> ScoreSession:
        o = self.options
        return ScoreSession(url, self._model, o.api_key, o.timeout, o.ca_file)

    def lines(self) -> Iterator[dict[str, Any]]:
        self._model, metadata = self.pool.call(lambda s: (s.model_name(), s.metadata()))
        spec = metadata["observation_spec"]
        prompt_key = next((f["key"] for f in spec if f["kind"] == "prompt"), None)
        stop_call = episode_stop_call((metadata.get("ood") or {}).get("episode"))
        if isinstance(self.source, DatasetInput):
            self.source.bind(spec)
        o, results = self.options, list(self.done)
        query = {"max_steps": o.max_steps, "tolerance": o.tolerance}
        for line in self.pool.score(self.source.pieces(len(results), o.batch), query, o.seed):
            results.append(line)
            yield line
        yield {"summary": summarize(results, stop_call, self.source.prompts(prompt_key))}


def score_file(
    server: str | Sequence[str],
    path: str | os.PathLike[str],
    options: ScoreOptions = ScoreOptions(),
) -> Iterator[dict[str, Any]]:
    """The result lines for the recorded file at ``path``, then ``{"summary": …}``. A
    ``.parquet`` file inside a LeRobot dataset goes with the dataset's task texts
    (``tasks``), so ``task_index`` reads as the prompt."""
    return ScoreJob(server, read_input(Path(path)), options).lines()


def score_dataset(
    server: str | Sequence[str],
    root: str | os.PathLike[str],
    options: ScoreOptions = ScoreOptions(),
    mapping: KeyMapping | None = None,
) -> Iterator[dict[str, Any]]:
    """The result lines for every frame of the LeRobot dataset folder ``root``: read and
    decoded ``options.batch`` frames at a time (``geco_client.lerobot.scoring``), each batch
    one msgpack request, then ``{"summary": …}`` over all of them."""
    source = DatasetInput(Path(root), mapping, options.batch)
    return ScoreJob(server, source, options).lines()


class _Progress:
    """A one-line progress bar on a terminal stream (plain counts when ``total`` is None)."""

    def __init__(self, total: int | None, stream: TextIO, enabled: bool, done: int = 0) -> None:
        self.total, self.stream, self.enabled = total, stream, enabled
        self.done, self.errors = done, 0

    def update(self, error: bool) -> None:
        self.done += 1
        self.errors += error
        if self.enabled and (self.done % 16 == 0 or self.done == self.total):
            self._draw()

    def _draw(self) -> None:
        if self.total:
            filled = round(30 * min(self.done, self.total) / self.total)
            bar = f"[{'#' * filled}{'.' * (30 - filled)}] {self.done}/{self.total}"
        else:
            bar = f"{self.done} items"
        self.stream.write(f"\rscoring {bar}  errors {self.errors}")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self._draw()
            self.stream.write("\n")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="geco-score", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "file", type=Path,
        help="recorded observations: .jsonl, .msgpack, .npz, .parquet, or a LeRobot dataset folder",
    )  # fmt: skip
    parser.add_argument(
        "--server", action="append", default=[], metavar="URL",
        help="http(s):// URL of a server or a load balancer; repeat it or give a comma list "
        f"for several replicas, over which the pieces are spread (default {DEFAULT_SERVER})",
    )  # fmt: skip
    parser.add_argument("--model", default=None, help="model name (default: the server's)")
    parser.add_argument(
        "--output", type=Path, default=None, help="per-item .csv, .jsonl or .parquet"
    )
    parser.add_argument(
        "--resume", action="store_true",
        help="continue the --output an interrupted run of the same job (same file and flags) "
        "left, scoring only the items it does not hold",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=None, help="item i gets seed + i")
    parser.add_argument("--max-steps", type=int, default=None, help="K_max for every item")
    parser.add_argument("--tolerance", type=float, default=None, help="τ for every item")
    parser.add_argument(
        "--concurrency", type=int, default=DEFAULT_CONCURRENCY, metavar="N",
        help=f"requests in flight at once (default {DEFAULT_CONCURRENCY}: about two per replica; "
        "one replica alone is compute-bound, more in flight there gains nothing)",
    )  # fmt: skip
    parser.add_argument(
        "--batch", type=int, default=DEFAULT_BATCH, metavar="N",
        help=f"items per request (default {DEFAULT_BATCH})",
    )  # fmt: skip
    parser.add_argument(
        "--retry-for", type=float, default=DEFAULT_RETRY_FOR_S, metavar="S",
        help="seconds a request keeps being retried (refused, replica gone) before the job "
        f"fails (default {DEFAULT_RETRY_FOR_S:g})",
    )  # fmt: skip
    parser.add_argument("--api-key", default=os.environ.get("GECO_API_KEY"), help="or GECO_API_KEY")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait per line")
    parser.add_argument("--ca-file", default=None, help="PEM bundle to trust for https")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    folder = parser.add_argument_group("a LeRobot dataset folder")
    folder.add_argument(
        "--rename", action="append", default=[], metavar="LEROBOT_KEY=KEY",
        help="the model's key for a LeRobot key (repeatable; default: '.' read as '/')",
    )  # fmt: skip
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        mapping = KeyMapping.from_flags(rename=args.rename)
        source = read_input(args.file, mapping, args.batch)
        options = ScoreOptions(
            model=args.model, api_key=args.api_key, timeout=args.timeout, seed=args.seed,
            max_steps=args.max_steps, tolerance=args.tolerance, ca_file=args.ca_file,
            concurrency=args.concurrency, batch=args.batch, retry_for=args.retry_for,
        )  # fmt: skip
        output = open_output(args.output, args.resume)
        job = ScoreJob(args.server or [DEFAULT_SERVER], source, options, output.done)
    except (OSError, ValueError) as exc:
        print(f"geco-score: error: {exc}", file=sys.stderr)
        return 2
    progress = _Progress(source.total, sys.stderr, not args.no_progress, len(output.done))
    progress.errors = sum("error" in r for r in output.done)
    summary: dict[str, Any] | None = None
    where = f"; --resume continues {args.output}" if args.output else ""
    try:
        for line in job.lines():
            if "summary" in line:
                summary = line["summary"]
                continue
            output.write(line)
            progress.update("error" in line)
            if progress.done % args.batch == 0:
                output.flush()
    except (ClientError, ValueError, ImportError) as exc:
        print(f"\ngeco-score: error: {exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ngeco-score: interrupted{where}", file=sys.stderr)
        return 130
    finally:
        progress.close()
        output.close(summary is not None)
    if summary is None:
        print("geco-score: error: the answer ended before its summary", file=sys.stderr)
        return 2
    if job.pool.retries:
        print(f"geco-score: {job.pool.retries} requests sent again", file=sys.stderr)
    print(json.dumps(summary, indent=2))
    return 1 if summary.get("errors") else 0


if __name__ == "__main__":
    sys.exit(main())
