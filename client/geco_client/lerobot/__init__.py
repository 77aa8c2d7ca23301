"""LeRobot datasets (``codebase_version`` v3.0 and v2.1), read without LeRobot or torch.

The reading lives in the client, which has no torch, so ``geco-score`` can stream a dataset
folder to a server; ``geco.lerobot`` builds training datasets on it and writes datasets. Needs
``pyarrow`` and ``av`` (PyAV): ``pip install 'geco-client[lerobot]'`` (or
``'geco-serve[lerobot]'``); importing this package is free, they load on first use.

- ``format``: ``meta/info.json``, the versions understood, :class:`LeRobotFormatError`;
- ``reader``: :class:`LeRobotReader`, the episodes, tasks, table columns and camera frames;
- ``video``: PyAV decoding (and encoding) of the mp4 files;
- ``mapping``: which LeRobot keys become which observation keys (:class:`KeyMapping`).
"""

from __future__ import annotations

from geco_client.lerobot.format import LeRobotFormatError, is_lerobot_dataset
from geco_client.lerobot.mapping import KeyMapping

__all__ = ["KeyMapping", "LeRobotFormatError", "is_lerobot_dataset"]
