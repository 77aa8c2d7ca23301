"""GeCO Serve robot-side client (no torch).

The transports, the action-chunk broker and the OOD watchdog arrive with the client issue;
this package already exists so the server can depend on it for the wire contract: the
openpi-compatible msgpack-numpy codec in :mod:`geco_client.msgpack_numpy`.
"""

from geco_client import msgpack_numpy
from geco_client.msgpack_numpy import CodecError

__version__ = "0.1.0"
__all__ = ["CodecError", "__version__", "msgpack_numpy"]
