"""The library's exception tree; each transport maps these to its status codes at one boundary.

GeCOError
├── CheckpointError    a checkpoint folder is missing, malformed or mismatched
├── DatasetError       a dataset folder is missing or malformed
└── ObservationError   a request's observation does not fit the model's spec
"""

from __future__ import annotations


class GeCOError(Exception):
    """Base of every error this library raises on purpose."""


class CheckpointError(GeCOError):
    def __init__(self, path: object, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


class DatasetError(GeCOError):
    def __init__(self, path: object, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


class ObservationError(GeCOError):
    """Names the offending key, so a client can fix its request."""

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"observation key {key!r}: {problem}")
        self.key = key
        self.problem = problem
