"""GeCO Serve robot-side client (no torch).

The transports, the action-chunk broker and the OOD watchdog arrive with the client issue;
this package already exists so the server can depend on it for the wire contract.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
