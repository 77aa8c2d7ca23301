"""``geco-score``: batch offline scoring of a recorded file on a server's ``/score`` route.

    geco-score episodes.npz --server http://127.0.0.1:8000 --output results.csv

The file is sent as it is (``.jsonl``/``.ndjson``: one observation per line; ``.msgpack``: a
list of observations or a map of arrays with leading dimension N; ``.npz``: arrays with
leading dimension N), the server's JSON-lines answer is read as it streams, one line per item
(``index``, ``nfe``, ``ood_score``, ``ood``, ``converged``, or ``error``), with a progress bar
on stderr; the items go to ``--output`` (``.csv`` or ``.jsonl``) and the server's summary is
printed as JSON. Exit status 0, 1 when some item failed, 2 on a usage or server error.
"""

from __future__ import annotations

import argparse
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
from geco_client.remote import _http_model

CONTENT_TYPES = {
    ".jsonl": "application/x-ndjson",
    ".ndjson": "application/x-ndjson",
    ".msgpack": "application/msgpack",
    ".npz": "application/x-npz",
}
CSV_FIELDS = ("index", "nfe", "ood_score", "ood", "converged", "error")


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
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            return len(archive[archive.files[0]]) if archive.files else None
    except (ValueError, TypeError, OSError, EOFError, zipfile.BadZipFile):
        return None  # the server says what is wrong with it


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
    ``{"summary": …}``. ``timeout`` bounds the wait for each line."""
    path = Path(path)
    content_type = CONTENT_TYPES.get(path.suffix.lower())
    if content_type is None:
        raise InvalidRequest(f"{path}: unknown format; use one of {', '.join(CONTENT_TYPES)}")
    parts = urlsplit(server)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"--server must be an http:// or https:// URL, got {server!r}")
    model = model or _http_model(parts.path.strip("/"), server)
    port = parts.port or 8000
    if parts.scheme == "https":
        context = ssl.create_default_context(cafile=ca_file)
        conn: http.client.HTTPConnection = http.client.HTTPSConnection(
            parts.hostname, port, timeout=timeout, context=context
        )
    else:
        conn = http.client.HTTPConnection(parts.hostname, port, timeout=timeout)
    headers = {"Authorization": f"Api-Key {api_key}"} if api_key else {}
    query = {
        k: v
        for k, v in (("seed", seed), ("max_steps", max_steps), ("tolerance", tolerance))
        if v is not None
    }
    try:
        if model is None:
            conn.request("GET", "/v1/models", headers=headers)
            response = conn.getresponse()
            body = response.read()
            if response.status != 200:
                raise _http_error(response.status, response.headers, body)
            model = str(json.loads(body)["default"])
        target = f"/v1/models/{quote(model, safe='')}/score"
        if query:
            target += "?" + urlencode(query)
        conn.request(
            "POST",
            target,
            body=path.read_bytes(),
            headers={**headers, "Content-Type": content_type, "Accept": "application/x-ndjson"},
        )
        response = conn.getresponse()
        if response.status != 200:
            raise _http_error(response.status, response.headers, response.read())
        while line := response.readline():
            if line.strip():
                yield json.loads(line)
    except TimeoutError:
        raise RequestTimeout(f"{server}: no answer within {timeout:g} s") from None
    except (ConnectionError, http.client.HTTPException, OSError) as exc:
        if isinstance(exc, ClientError):
            raise
        raise ServerUnavailable(f"{server}: {exc or type(exc).__name__}") from None
    finally:
        conn.close()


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
    handle = output.open("w", newline="")
    if output.suffix.lower() == ".csv":
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()

        def write_csv(item: dict[str, Any]) -> None:
            row = dict(item)
            if "error" in row:
                row["error"] = f"{row['error'].get('code')}: {row['error'].get('message')}"
            writer.writerow(row)

        return write_csv, handle.close

    def write_json(item: dict[str, Any]) -> None:
        handle.write(json.dumps(item) + "\n")

    return write_json, handle.close


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="geco-score", description=__doc__.split("\n\n")[0])
    parser.add_argument("file", type=Path, help="recorded observations: .jsonl, .msgpack, .npz")
    parser.add_argument("--server", default="http://127.0.0.1:8000", help="http(s):// URL")
    parser.add_argument("--model", default=None, help="model name (default: the server's)")
    parser.add_argument("--output", type=Path, default=None, help="per-item .csv or .jsonl")
    parser.add_argument("--seed", type=int, default=None, help="item i gets seed + i")
    parser.add_argument("--max-steps", type=int, default=None, help="K_max for every item")
    parser.add_argument("--tolerance", type=float, default=None, help="τ for every item")
    parser.add_argument("--api-key", default=os.environ.get("GECO_API_KEY"), help="or GECO_API_KEY")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait per line")
    parser.add_argument("--ca-file", default=None, help="PEM bundle to trust for https")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.output is not None and args.output.suffix.lower() not in (".csv", ".jsonl"):
        print("geco-score: error: --output must end in .csv or .jsonl", file=sys.stderr)
        return 2
    try:
        data = args.file.read_bytes()
    except OSError as exc:
        print(f"geco-score: error: {exc}", file=sys.stderr)
        return 2
    progress = _Progress(count_items(args.file, data), sys.stderr, not args.no_progress)
    write, close = _writer(args.output)
    summary: dict[str, Any] | None = None
    try:
        for line in score_file(
            args.server,
            args.file,
            model=args.model,
            api_key=args.api_key,
            timeout=args.timeout,
            seed=args.seed,
            max_steps=args.max_steps,
            tolerance=args.tolerance,
            ca_file=args.ca_file,
        ):
            if "summary" in line:
                summary = line["summary"]
                continue
            write(line)
            progress.update("error" in line)
    except (ClientError, ValueError) as exc:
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
