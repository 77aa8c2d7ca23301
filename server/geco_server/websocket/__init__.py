"""openpi's WebSocket protocol (metadata frame, then lock-step msgpack-numpy)."""
