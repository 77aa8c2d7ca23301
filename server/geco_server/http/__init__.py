"""The native HTTP API (``/v1``), batch scoring, health, ``/metrics``, and the ASGI app."""
