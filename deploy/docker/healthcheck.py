"""Container health check: exit 0 when the server on this host answers ``GET /readyz`` 200.

Ready means every model is loaded and warmed up and the server is not draining, so a
container turns unhealthy as soon as SIGTERM starts the drain. The port is
``GECO_HTTP_PORT`` (8000); with ``GECO_TLS_CERT_FILE`` set the check speaks HTTPS to
127.0.0.1 without verifying the certificate (it names the public host, not the loopback).
Standard library only: the image runs it with the server's Python, no curl needed.

    python healthcheck.py            # exit 0 ready, 1 not ready or no answer
    python healthcheck.py /healthz   # another path: liveness (podman kube play's probe)
"""

from __future__ import annotations

import os
import ssl
import sys
import urllib.error
import urllib.request


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    path = args[0] if args else "/readyz"
    if not path.startswith("/"):
        print(f"healthcheck.py: the path must start with '/', got {path!r}", file=sys.stderr)
        return 2
    port = int(os.environ.get("GECO_HTTP_PORT", "8000"))
    tls = bool(os.environ.get("GECO_TLS_CERT_FILE"))
    url = f"{'https' if tls else 'http'}://127.0.0.1:{port}{path}"
    handlers: list[urllib.request.BaseHandler] = [urllib.request.ProxyHandler({})]
    if tls:
        context = ssl.create_default_context()
        context.check_hostname = False
        context.verify_mode = ssl.CERT_NONE
        handlers.append(urllib.request.HTTPSHandler(context=context))
    opener = urllib.request.build_opener(*handlers)
    try:
        with opener.open(url, timeout=4.0):  # inside the HEALTHCHECK's --timeout=5s
            return 0
    except urllib.error.HTTPError as exc:
        print(f"{url}: {exc.code}", file=sys.stderr)
    except (OSError, ValueError) as exc:
        print(f"{url}: {exc}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
