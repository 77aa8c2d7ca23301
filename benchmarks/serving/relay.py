"""A rate-limited TCP relay on loopback: a constrained link between a client and a server.

Each direction of the link is a token bucket on bytes (``rate_bps``: a chunk occupies the link
for ``len * 8 / rate_bps`` seconds after the previous one, so bytes leave at the link's rate)
followed by a delay line (``delay_s`` one way: a chunk is delivered that long after it left).
Directions are independent (full duplex) and shared by every connection through the relay,
like one WiFi link. Bytes relayed are counted per direction in a small file the parent reads.

Only loopback is ever listened on or connected to: the relay refuses any other address. It
runs as a process of its own (:func:`start`; ``python -m benchmarks.serving.relay TARGET_PORT
MBIT DELAY_MS COUNTERS``), importing nothing but the standard library, so relaying never
competes with the measuring client for the GIL and starts in well under a second.
"""

from __future__ import annotations

import asyncio
import contextlib
import mmap
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

#: The repository root: ``python -m benchmarks.serving.relay`` runs from there.
ROOT = Path(__file__).resolve().parents[2]

READ_BYTES = 16 * 1024
LOOPBACK = "127.0.0.1"
COUNTERS = struct.Struct("<qq")  # bytes client→server, server→client


@dataclass
class LinkDirection:
    """One direction: when the link is next free, and the bytes that went through."""

    rate_bps: float
    delay_s: float
    free_at: float = 0.0
    relayed: int = 0

    def departure(self, size: int) -> float:
        """When a chunk of ``size`` bytes, offered now, has left the link's far end."""
        start = max(time.monotonic(), self.free_at)
        self.free_at = start + (size * 8 / self.rate_bps if self.rate_bps else 0.0)
        return self.free_at + self.delay_s


class Counters:
    """The two byte counts, in a 16-byte shared file (written by the relay)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def read(self) -> tuple[int, int]:
        with open(self.path, "rb") as f:
            data = f.read(COUNTERS.size)
        return COUNTERS.unpack(data) if len(data) == COUNTERS.size else (0, 0)


async def _pipe(
    reader: asyncio.StreamReader,
    writer: asyncio.StreamWriter,
    link: LinkDirection,
    publish: object,
) -> None:
    pending: deque[tuple[float, bytes]] = deque()
    arrived = asyncio.Event()
    done = False

    async def deliver() -> None:
        while pending or not done:
            if not pending:
                arrived.clear()
                await arrived.wait()
                continue
            at, chunk = pending.popleft()
            wait = at - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(chunk)
            await writer.drain()
            link.relayed += len(chunk)
            publish()  # type: ignore[operator]

    sender = asyncio.create_task(deliver())
    try:
        while chunk := await reader.read(READ_BYTES):
            pending.append((link.departure(len(chunk)), chunk))
            arrived.set()
    except (ConnectionError, OSError):
        pass
    finally:
        done = True
        arrived.set()
        with contextlib.suppress(ConnectionError, OSError, asyncio.CancelledError):
            await sender
        with contextlib.suppress(ConnectionError, OSError):
            writer.close()


async def _serve(target_port: int, rate_bps: float, delay_s: float, counters: Path) -> None:
    up, down = LinkDirection(rate_bps, delay_s), LinkDirection(rate_bps, delay_s)
    with open(counters, "r+b") as f:
        shared = mmap.mmap(f.fileno(), COUNTERS.size)

    def publish() -> None:
        COUNTERS.pack_into(shared, 0, up.relayed, down.relayed)

    async def connection(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            far_reader, far_writer = await asyncio.open_connection(LOOPBACK, target_port)
        except OSError:
            writer.close()
            return
        for sock in (writer.get_extra_info("socket"), far_writer.get_extra_info("socket")):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        await asyncio.gather(
            _pipe(reader, far_writer, up, publish), _pipe(far_reader, writer, down, publish)
        )

    server = await asyncio.start_server(connection, LOOPBACK, 0)
    print(server.sockets[0].getsockname()[1], flush=True)  # the parent waits for the port
    async with server:
        await server.serve_forever()


@dataclass
class Relay:
    """A started relay: its port and its byte counters (client→server, server→client)."""

    port: int
    process: subprocess.Popen[bytes]
    counters: Counters

    def bytes(self) -> tuple[int, int]:
        return self.counters.read()

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(10)
        self.counters.path.unlink(missing_ok=True)


def start(target_port: int, rate_mbit: float, delay_ms: float) -> Relay:
    """A relay on a free 127.0.0.1 port to 127.0.0.1:``target_port`` (``rate_mbit`` 0: no
    limit), ready when this returns."""
    fd, name = tempfile.mkstemp(prefix="geco-relay-")
    os.write(fd, bytes(COUNTERS.size))
    os.close(fd)
    args = [sys.executable, "-m", "benchmarks.serving.relay", str(target_port), str(rate_mbit)]
    args += [str(delay_ms), name]
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, cwd=ROOT)
    assert process.stdout is not None
    line = process.stdout.readline()  # the port, once it listens (or EOF if it failed)
    if not line.strip().isdigit():
        process.kill()
        raise RuntimeError(f"the relay did not start (exit {process.wait(10)})")
    return Relay(int(line), process, Counters(Path(name)))


def main() -> None:
    target_port, rate_mbit, delay_ms, counters = sys.argv[1:5]
    # A link is not a CPU competitor: on a loaded machine, keep the relay's wake-ups on time.
    with contextlib.suppress(OSError):
        os.nice(-5)
    rate = float(rate_mbit) * 1e6
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_serve(int(target_port), rate, float(delay_ms) / 1e3, Path(counters)))


if __name__ == "__main__":
    main()
