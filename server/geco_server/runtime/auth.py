"""API-key authentication, the same check for every transport.

A client presents its key in the ``Authorization`` header (gRPC: the ``authorization``
metadata) as ``Api-Key <key>`` — what ``openpi_client.WebsocketClientPolicy(api_key=...)``
sends — or as ``Bearer <key>``; the scheme is case-insensitive. Keys live in a file, one per
line. No key configured means no authentication (the local-development default); openpi's own
server never checks the header it is sent, this one does once a key file is given.

Error messages never echo a key, and comparison does not leak how much of a key matched.
"""

from __future__ import annotations

import hashlib
import hmac
import os

__all__ = ["SCHEMES", "authorized", "load_api_keys"]

#: Accepted ``Authorization`` schemes, lower-cased.
SCHEMES = frozenset({"api-key", "bearer"})


def load_api_keys(path: str | os.PathLike[str]) -> frozenset[str]:
    """Read API keys from ``path``: one per line; blank lines and ``#`` comment lines ignored.

    Raises ``ValueError`` naming ``path`` if it is missing or unreadable, holds no key, or a line
    holds whitespace inside a key (a header could never carry it).
    """
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read API key file {os.fspath(path)!r}: {err}") from None
    keys = set()
    for number, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if len(line.split()) != 1:
            raise ValueError(
                f"API key file {os.fspath(path)!r} line {number}: a key cannot contain whitespace"
            )
        keys.add(line)
    if not keys:
        raise ValueError(f"API key file {os.fspath(path)!r} holds no key")
    return frozenset(keys)


def _digest(key: str) -> bytes:
    # Hashing first makes every comparison the same length, so compare_digest's time does not
    # even depend on the key's length; surrogatepass keeps any str encodable.
    return hashlib.sha256(key.encode("utf-8", "surrogatepass")).digest()


def authorized(header: str | None, keys: frozenset[str]) -> bool:
    """Whether an ``Authorization`` header value carries one of ``keys``.

    ``Api-Key <key>`` and ``Bearer <key>`` are accepted (any case for the scheme). When ``keys``
    is empty, everything is authorized. Every key is compared, in constant time, on every call.
    """
    if not keys:
        return True
    if header is None:
        return False
    parts = header.split()
    if len(parts) != 2 or parts[0].lower() not in SCHEMES:
        return False
    candidate = _digest(parts[1])
    found = False
    for key in keys:
        # No short-circuit: the time taken does not say which key (if any) matched.
        found |= hmac.compare_digest(candidate, _digest(key))
    return found
