"""A rolling restart behind HAProxy, counted request by request."""
