"""``geco-score --output``: the per-item results, written in item order as they come, so that
an interrupted job leaves a valid prefix that ``--resume`` continues.

``.jsonl``: one result per line, as the server answered it. ``.csv``: the columns
:data:`CSV_FIELDS` (an error as ``CODE: message``). ``.parquet``: the same columns as a table
(the one a user joins back to a LeRobot dataset on ``episode_index`` and ``frame_index``); a
parquet file is whole or nothing, so the rows go to ``<output>.partial.jsonl`` first and become
the table when the job ends. Each write is flushed a piece at a time.

:func:`open_output` with ``resume`` reads back what an earlier run of the same job wrote: the
results of items ``0`` to ``k - 1`` (a torn last line is cut off), so the job goes on from item
``k`` and the summary still covers every item.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

CSV_FIELDS = (
    "index", "episode_index", "frame_index", "nfe", "ood_score", "ood", "converged", "error",
)  # fmt: skip
OUTPUTS = (".csv", ".jsonl", ".parquet")
_INTS = ("index", "episode_index", "frame_index", "nfe")
_BOOLS = ("ood", "converged")


class ResumeError(ValueError):
    """An output file that is not the start of this job's results."""


class Output:
    """Where results go, in item order; ``done`` holds what an earlier run had written.
    ``close(complete)``: ``complete`` when every item was written (a parquet table is
    written then; else its rows stay in the ``.partial.jsonl`` file for ``--resume``)."""

    def __init__(
        self,
        write: Callable[[dict[str, Any]], None],
        flush: Callable[[], None],
        close: Callable[[bool], None],
        done: list[dict[str, Any]],
    ) -> None:
        self.write, self.flush, self.close, self.done = write, flush, close, done


def open_output(output: Path | None, resume: bool = False) -> Output:
    """The writer of ``output`` (None: nowhere), continuing it when ``resume``."""
    if output is None:
        return Output(lambda _: None, lambda: None, lambda _: None, [])
    suffix = output.suffix.lower()
    if suffix not in OUTPUTS:
        raise ValueError(f"--output must end in {', '.join(OUTPUTS)}")
    output.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".parquet":
        return _parquet(output, resume)
    done = _read_prefix(output, suffix) if resume and output.exists() else []
    handle = output.open("a" if done else "w", newline="")
    if suffix == ".csv":
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS, extrasaction="ignore")
        if not done:
            writer.writeheader()
        return Output(lambda i: writer.writerow(flat(i)), handle.flush, _closer(handle), done)
    return Output(lambda i: _write_json(handle, i), handle.flush, _closer(handle), done)


def _closer(handle: TextIO) -> Callable[[bool], None]:
    return lambda _: handle.close()


def flat(item: dict[str, Any]) -> dict[str, Any]:
    """A result as a row of :data:`CSV_FIELDS` (its error as ``CODE: message``)."""
    row = dict(item)
    if isinstance(row.get("error"), dict):
        row["error"] = f"{row['error'].get('code')}: {row['error'].get('message')}"
    return row


def _write_json(handle: TextIO, item: dict[str, Any]) -> None:
    handle.write(json.dumps(item) + "\n")


def _read_prefix(path: Path, suffix: str) -> list[dict[str, Any]]:
    """The results in ``path``, after cutting off a torn last line; they must be items
    0, 1, 2, … in order."""
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        with path.open("r+b") as handle:
            handle.truncate(end)  # an interrupted write: that item is scored again
    text = data[:end].decode()
    if suffix == ".csv":
        reader = csv.DictReader(io.StringIO(text, newline=""))
        if text and tuple(reader.fieldnames or ()) != CSV_FIELDS:
            raise ResumeError(f"{path}: its header is not {','.join(CSV_FIELDS)}")
        results = [_from_row(row) for row in reader]
        if not text:  # not even a header: start the file again
            return []
    else:
        results = []
        for number, line in enumerate(text.splitlines(), 1):
            try:
                results.append(json.loads(line))
            except ValueError:
                raise ResumeError(f"{path}: line {number} is not JSON") from None
    for position, result in enumerate(results):
        if not isinstance(result, dict) or result.get("index") != position:
            raise ResumeError(f"{path}: result {position} is not item {position} of a job")
    return results


def _from_row(row: dict[str, Any]) -> dict[str, Any]:
    """A CSV row as the result it was written from (an error as ``{code, message}``)."""
    out: dict[str, Any] = {}
    for key, value in row.items():
        if value in ("", None):
            continue
        if key in _INTS:
            out[key] = int(value)
        elif key in _BOOLS:
            out[key] = value if isinstance(value, bool) else value == "True"
        elif key == "ood_score":
            out[key] = float(value)
        elif key == "error":
            code, _, message = value.partition(": ")
            out[key] = {"code": code, "message": message}
    return out


def _parquet(output: Path, resume: bool) -> Output:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise ValueError(
            "--output .parquet needs pyarrow: pip install 'geco-client[lerobot]'"
        ) from exc
    journal = output.with_name(output.name + ".partial.jsonl")
    types = {
        "index": pa.int64(), "episode_index": pa.int64(), "frame_index": pa.int64(),
        "nfe": pa.int64(), "ood_score": pa.float64(), "ood": pa.bool_(),
        "converged": pa.bool_(), "error": pa.string(),
    }  # fmt: skip
    done: list[dict[str, Any]] = []
    if resume and journal.exists():
        done = _read_prefix(journal, ".jsonl")
    elif resume and output.exists():  # a job that had finished: every row is there
        done = [_from_row(row) for row in pq.read_table(output).to_pylist()]
        journal.write_text("".join(json.dumps(r) + "\n" for r in done))
    handle = journal.open("a" if done else "w")

    def close(complete: bool) -> None:
        handle.close()
        if not complete:
            return
        rows = [flat(json.loads(line)) for line in journal.read_text().splitlines()]
        columns = {k: pa.array([r.get(k) for r in rows], type=t) for k, t in types.items()}
        pq.write_table(pa.table(columns), output)
        journal.unlink()

    return Output(lambda item: _write_json(handle, item), handle.flush, close, done)
