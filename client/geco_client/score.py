"""``geco-score``: batch offline scoring of a recorded file on a server's ``/score`` route.

    geco-score episodes.npz --server http://127.0.0.1:8000 --output results.csv
    geco-score my_lerobot_dataset/ --output scores.parquet

The file is sent as it is (``.jsonl``/``.ndjson``: one observation per line; ``.msgpack``: a
list of observations or a map of arrays with leading dimension N; ``.npz``: arrays with
leading dimension N; ``.parquet``: one observation per row, such as a LeRobot data file, sent
with its dataset's task texts). The server's JSON-lines answer is read as it streams, one line
per item (``index``, ``nfe``, ``ood_score``, ``ood``, ``converged``, or ``error``), with a
progress bar on stderr; the items go to ``--output`` (``.csv``, ``.jsonl`` or ``.parquet``) and
the server's summary is printed as JSON. A LeRobot dataset folder is read here instead (the
model's state, cameras and prompt, ``geco_client.lerobot``), sent ``--batch`` frames per
request, and its summary computed over all of them. Results of LeRobot data carry
``episode_index`` and ``frame_index``, and their summary an ``episodes`` table. Exit status 0,
1 when some item failed, 2 on a usage or server error.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import http.client
import io
import json
import os
import ssl
import sys
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TextIO
from urllib.parse import quote, urlencode, urlsplit

import numpy as np

from geco_client import msgpack_numpy
from geco_client._http import _http_error
from geco_client.errors import ClientError, InvalidRequest, RequestTimeout, ServerUnavailable
from geco_client.lerobot.format import LeRobotFormatError, is_lerobot_dataset
from geco_client.lerobot.mapping import KeyMapping
from geco_client.remote import _http_model
from geco_client.summary import episode_stop_call, summarize

CONTENT_TYPES = {
    ".jsonl": "application/x-ndjson",
    ".ndjson": "application/x-ndjson",
    ".msgpack": "application/msgpack",
    ".npz": "application/x-npz",
    ".parquet": "application/vnd.apache.parquet",
}
PARQUET = CONTENT_TYPES[".parquet"]
CSV_FIELDS = (
    "index", "episode_index", "frame_index", "nfe", "ood_score", "ood", "converged", "error",
)  # fmt: skip
OUTPUTS = (".csv", ".jsonl", ".parquet")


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


class ScoreSession:
    """One HTTP(S) connection to a server's scoring route (kept open across requests)."""

    def __init__(
        self,
        server: str,
        model: str | None = None,
        api_key: str | None = None,
        timeout: float = 60.0,
        ca_file: str | None = None,
    ) -> None:
        parts = urlsplit(server)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"--server must be an http:// or https:// URL, got {server!r}")
        self.server, self.timeout = server, timeout
        self.model = model or _http_model(parts.path.strip("/"), server)
        port = parts.port or 8000
        if parts.scheme == "https":
            context = ssl.create_default_context(cafile=ca_file)
            self.conn: http.client.HTTPConnection = http.client.HTTPSConnection(
                parts.hostname, port, timeout=timeout, context=context
            )
        else:
            self.conn = http.client.HTTPConnection(parts.hostname, port, timeout=timeout)
        self.headers = {"Authorization": f"Api-Key {api_key}"} if api_key else {}

    @contextlib.contextmanager
    def _errors(self) -> Iterator[None]:
        try:
            yield
        except TimeoutError:
            raise RequestTimeout(f"{self.server}: no answer within {self.timeout:g} s") from None
        except (ConnectionError, http.client.HTTPException, OSError) as exc:
            if isinstance(exc, ClientError):
                raise
            raise ServerUnavailable(f"{self.server}: {exc or type(exc).__name__}") from None

    def _get(self, path: str) -> Any:
        with self._errors():
            self.conn.request("GET", path, headers=self.headers)
            response = self.conn.getresponse()
            body = response.read()
            if response.status != 200:
                raise _http_error(response.status, response.headers, body)
            return json.loads(body)

    def model_name(self) -> str:
        """The model scored: the one asked for, else the server's default."""
        if self.model is None:
            self.model = str(self._get("/v1/models")["default"])
        return self.model

    def metadata(self) -> dict[str, Any]:
        """``GET /v1/models/{model}``: its observation spec and the rest."""
        return dict(self._get(f"/v1/models/{quote(self.model_name(), safe='')}"))

    def score(
        self, body: bytes, content_type: str, query: dict[str, Any]
    ) -> Iterator[dict[str, Any]]:
        """The answer's lines to one scoring request, as they stream."""
        target = f"/v1/models/{quote(self.model_name(), safe='')}/score"
        query = {k: v for k, v in query.items() if v is not None}
        if query:
            target += "?" + urlencode(query)
        with self._errors():
            self.conn.request(
                "POST",
                target,
                body=body,
                headers={
                    **self.headers,
                    "Content-Type": content_type,
                    "Accept": "application/x-ndjson",
                },
            )
            response = self.conn.getresponse()
            if response.status != 200:
                raise _http_error(response.status, response.headers, response.read())
            while line := response.readline():
                if line.strip():
                    yield json.loads(line)

    def close(self) -> None:
        self.conn.close()


def score_file(
    server: str,
    path: str | os.PathLike[str],
    *,
    model: str | None = None,
    api_key: str | None = None,
    timeout: float = 60.0,
    seed: int | None = None,
    max_steps: int | None = None,
    tolerance: float | None = None,
    ca_file: str | None = None,
) -> Iterator[dict[str, Any]]:
    """The server's result lines for the file at ``path``, as they stream: one per item, then
    ``{"summary": …}``. ``timeout`` bounds the wait for each line. A ``.parquet`` file inside
    a LeRobot dataset goes with the dataset's task texts (``tasks``), so ``task_index`` reads
    as the prompt."""
    path = Path(path)
    content_type = CONTENT_TYPES.get(path.suffix.lower())
    if content_type is None:
        raise InvalidRequest(f"{path}: unknown format; use one of {', '.join(CONTENT_TYPES)}")
    session = ScoreSession(server, model, api_key, timeout, ca_file)
    query: dict[str, Any] = {"seed": seed, "max_steps": max_steps, "tolerance": tolerance}
    if content_type == PARQUET:
        tasks = dataset_tasks(path)
        query["tasks"] = json.dumps(tasks) if tasks is not None else None
    try:
        yield from session.score(path.read_bytes(), content_type, query)
    finally:
        session.close()


def score_dataset(
    server: str,
    root: str | os.PathLike[str],
    *,
    model: str | None = None,
    api_key: str | None = None,
    timeout: float = 60.0,
    seed: int | None = None,
    max_steps: int | None = None,
    tolerance: float | None = None,
    ca_file: str | None = None,
    batch: int = 256,
    mapping: KeyMapping | None = None,
) -> Iterator[dict[str, Any]]:
    """The result lines for every frame of the LeRobot dataset folder ``root``: read and
    decoded ``batch`` frames at a time (``geco_client.lerobot.scoring``), each batch one msgpack
    request, the items numbered across batches (item i gets ``seed + i``), then
    ``{"summary": …}`` over all of them, computed here as the server computes its own."""
    from geco_client.lerobot.reader import LeRobotReader
    from geco_client.lerobot.scoring import dataset_batches

    if batch < 1:
        raise ValueError(f"--batch must be ≥ 1, got {batch}")
    reader = LeRobotReader(root)
    session = ScoreSession(server, model, api_key, timeout, ca_file)
    results: list[dict[str, Any]] = []
    prompts: dict[int, str] = {}
    try:
        metadata = session.metadata()
        spec = metadata["observation_spec"]
        prompt_key = next((f["key"] for f in spec if f["kind"] == "prompt"), None)
        stop_call = episode_stop_call((metadata.get("ood") or {}).get("episode"))
        for items in dataset_batches(reader, spec, mapping, batch):
            if prompt_key is not None:
                for item in items:
                    if isinstance(item.get(prompt_key), str):
                        prompts.setdefault(item["episode_index"], item[prompt_key])
            offset = len(results)
            query = {
                "seed": None if seed is None else seed + offset,
                "max_steps": max_steps,
                "tolerance": tolerance,
            }
            body = msgpack_numpy.packb(items)
            for line in session.score(body, "application/msgpack", query):
                if "summary" in line:
                    continue
                line["index"] = offset + int(line["index"])
                results.append(line)
                yield line
    finally:
        session.close()
    yield {"summary": summarize(results, stop_call, prompts)}


def dataset_tasks(path: Path) -> list[str] | None:
    """The task texts of the LeRobot dataset holding the data file ``path`` (None: none)."""
    for folder in path.resolve().parents:
        if is_lerobot_dataset(folder):
            from geco_client.lerobot.reader import LeRobotReader

            try:
                return LeRobotReader(folder).tasks
            except LeRobotFormatError:
                return None
    return None


class _Progress:
    """A one-line progress bar on a terminal stream (plain counts when ``total`` is None)."""

    def __init__(self, total: int | None, stream: TextIO, enabled: bool) -> None:
        self.total, self.stream, self.enabled, self.done, self.errors = total, stream, enabled, 0, 0

    def update(self, error: bool) -> None:
        self.done += 1
        self.errors += error
        if self.enabled and (self.done % 16 == 0 or self.done == self.total):
            self._draw()

    def _draw(self) -> None:
        if self.total:
            filled = round(30 * self.done / self.total)
            bar = f"[{'#' * filled}{'.' * (30 - filled)}] {self.done}/{self.total}"
        else:
            bar = f"{self.done} items"
        self.stream.write(f"\rscoring {bar}  errors {self.errors}")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self._draw()
            self.stream.write("\n")


def _writer(output: Path | None) -> tuple[Callable[[dict[str, Any]], None], Callable[[], None]]:
    if output is None:
        return (lambda _: None), (lambda: None)
    output.parent.mkdir(parents=True, exist_ok=True)
    if output.suffix.lower() == ".parquet":
        return _parquet_writer(output)
    handle = output.open("w", newline="")
    if output.suffix.lower() == ".csv":
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()

        def write_csv(item: dict[str, Any]) -> None:
            writer.writerow(_flat(item))

        return write_csv, handle.close

    def write_json(item: dict[str, Any]) -> None:
        handle.write(json.dumps(item) + "\n")

    return write_json, handle.close


def _flat(item: dict[str, Any]) -> dict[str, Any]:
    row = dict(item)
    if "error" in row:
        row["error"] = f"{row['error'].get('code')}: {row['error'].get('message')}"
    return row


def _parquet_writer(output: Path) -> tuple[Callable[[dict[str, Any]], None], Callable[[], None]]:
    """The results as a parquet table of ``CSV_FIELDS`` (the one a user joins back to a
    LeRobot dataset on ``episode_index`` and ``frame_index``), written when scoring ends."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise ValueError(
            "--output .parquet needs pyarrow: pip install 'geco-client[lerobot]'"
        ) from exc
    rows: list[dict[str, Any]] = []
    types = {
        "index": pa.int64(), "episode_index": pa.int64(), "frame_index": pa.int64(),
        "nfe": pa.int64(), "ood_score": pa.float64(), "ood": pa.bool_(),
        "converged": pa.bool_(), "error": pa.string(),
    }  # fmt: skip

    def close() -> None:
        columns = {k: pa.array([r.get(k) for r in rows], type=t) for k, t in types.items()}
        pq.write_table(pa.table(columns), output)

    return (lambda item: rows.append(_flat(item))), close


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="geco-score", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "file", type=Path,
        help="recorded observations: .jsonl, .msgpack, .npz, .parquet, or a LeRobot dataset folder",
    )  # fmt: skip
    parser.add_argument("--server", default="http://127.0.0.1:8000", help="http(s):// URL")
    parser.add_argument("--model", default=None, help="model name (default: the server's)")
    parser.add_argument(
        "--output", type=Path, default=None, help="per-item .csv, .jsonl or .parquet"
    )
    parser.add_argument("--seed", type=int, default=None, help="item i gets seed + i")
    parser.add_argument("--max-steps", type=int, default=None, help="K_max for every item")
    parser.add_argument("--tolerance", type=float, default=None, help="τ for every item")
    parser.add_argument("--api-key", default=os.environ.get("GECO_API_KEY"), help="or GECO_API_KEY")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait per line")
    parser.add_argument("--ca-file", default=None, help="PEM bundle to trust for https")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    folder = parser.add_argument_group("a LeRobot dataset folder")
    folder.add_argument("--batch", type=int, default=256, help="frames per request (256)")
    folder.add_argument(
        "--rename", action="append", default=[], metavar="LEROBOT_KEY=KEY",
        help="the model's key for a LeRobot key (repeatable; default: '.' read as '/')",
    )  # fmt: skip
    return parser


def _lines(args: argparse.Namespace) -> tuple[Iterator[dict[str, Any]], int | None]:
    """The result lines to read and how many items they are (None: unknown)."""
    common = {
        "model": args.model,
        "api_key": args.api_key,
        "timeout": args.timeout,
        "seed": args.seed,
        "max_steps": args.max_steps,
        "tolerance": args.tolerance,
        "ca_file": args.ca_file,
    }
    if args.file.is_dir():
        if not is_lerobot_dataset(args.file):
            raise ValueError(f"{args.file}: a folder must be a LeRobot dataset (meta/info.json)")
        from geco_client.lerobot.format import read_info

        total = read_info(args.file).total_frames or None
        mapping = KeyMapping.from_flags(rename=args.rename)
        lines = score_dataset(args.server, args.file, batch=args.batch, mapping=mapping, **common)
        return lines, total
    data = args.file.read_bytes()
    return score_file(args.server, args.file, **common), count_items(args.file, data)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.output is not None and args.output.suffix.lower() not in OUTPUTS:
        print(f"geco-score: error: --output must end in {', '.join(OUTPUTS)}", file=sys.stderr)
        return 2
    try:
        lines, total = _lines(args)
        write, close = _writer(args.output)
    except (OSError, ValueError) as exc:
        print(f"geco-score: error: {exc}", file=sys.stderr)
        return 2
    progress = _Progress(total, sys.stderr, not args.no_progress)
    summary: dict[str, Any] | None = None
    try:
        for line in lines:
            if "summary" in line:
                summary = line["summary"]
                continue
            write(line)
            progress.update("error" in line)
    except (ClientError, ValueError, ImportError) as exc:
        print(f"\ngeco-score: error: {exc}", file=sys.stderr)
        return 2
    finally:
        progress.close()
        close()
    if summary is None:
        print("geco-score: error: the server's answer ended before its summary", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 1 if summary.get("errors") else 0


if __name__ == "__main__":
    sys.exit(main())
