"""One HTTP(S) connection to a server's scoring route, ``POST /v1/models/{model}/score``.

Standard library ``http.client``, kept alive across requests; every failure is one of the
client's errors (``geco_client.errors``): a connection refused or dropped mid-answer is
``ServerUnavailable``, a line not come within ``timeout`` seconds ``RequestTimeout``.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import ssl
from collections.abc import Iterator
from typing import Any
from urllib.parse import quote, urlencode, urlsplit

from geco_client._http import _http_error
from geco_client.errors import ClientError, RequestTimeout, ServerUnavailable
from geco_client.remote import _http_model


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
