"""The caller's OpenTelemetry context as W3C ``traceparent``/``tracestate`` on every call.

Only where ``opentelemetry`` (its API) is importable and a span is current: then the server's
spans join the robot's trace. Otherwise (and always without the package) nothing is sent.
The package is looked for at the first call, not when ``geco_client`` is imported.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

_UNSET: Any = object()
_inject: Callable[[dict[str, str]], None] | None = _UNSET


def _injector() -> Callable[[dict[str, str]], None] | None:
    global _inject
    if _inject is _UNSET:
        try:
            from opentelemetry.propagate import inject
        except ImportError:  # the client never needs opentelemetry
            _inject = None
        else:
            _inject = inject
    return _inject


def trace_headers() -> dict[str, str]:
    """``traceparent`` (and ``tracestate``) of the current span; empty when there is none."""
    inject = _injector()
    if inject is None:
        return {}
    carrier: dict[str, str] = {}
    inject(carrier)
    return carrier
