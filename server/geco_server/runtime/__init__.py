"""The server core: settings, models, schedulers, the typed data plane, metrics, counting."""
