"""GeCO Serve robot-side client (no torch): numpy, msgpack, websockets; gRPC as an extra.

    import geco_client

    with geco_client.connect("ws://127.0.0.1:8000") as policy:
        reply = policy.infer({"observation/state": state, "prompt": "close the drawer"})
        reply["actions"]  # float32 [horizon, action_dim]; also nfe, ood_score, ood, …

``ActionChunkBroker`` hands out one action per control step from the last chunk;
``OODWatchdog`` stops an episode at the server's first OOD flag. Errors are the tree of
:mod:`geco_client.errors`. The wire codec is :mod:`geco_client.msgpack_numpy`.
"""

from geco_client import msgpack_numpy
from geco_client.broker import ActionChunkBroker
from geco_client.errors import (
    ClientError,
    InvalidRequest,
    ModelNotFound,
    Overloaded,
    RequestTimeout,
    ServerError,
    ServerUnavailable,
    Unauthenticated,
)
from geco_client.msgpack_numpy import CodecError
from geco_client.policy import BasePolicy
from geco_client.remote import RemotePolicy, connect
from geco_client.watchdog import OODStop, OODWatchdog

__version__ = "0.1.0"
__all__ = [
    "ActionChunkBroker",
    "BasePolicy",
    "ClientError",
    "CodecError",
    "InvalidRequest",
    "ModelNotFound",
    "OODStop",
    "OODWatchdog",
    "Overloaded",
    "RemotePolicy",
    "RequestTimeout",
    "ServerError",
    "ServerUnavailable",
    "Unauthenticated",
    "__version__",
    "connect",
    "msgpack_numpy",
]
