"""What the LeRobot tests share about their server (the fixtures are in ``conftest.py``)."""

from __future__ import annotations

from pathlib import Path

from server_harness import ServerProcess

ROOT = Path(__file__).resolve().parents[2]
#: The operator alias the test server gives ``geco-metaworld-mt10``.
ALIAS = "user/act_so100"


class LeRobotServer:
    """A server process and its LeRobot port."""

    def __init__(self, process: ServerProcess, port: int) -> None:
        self.process, self.port = process, port

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"
