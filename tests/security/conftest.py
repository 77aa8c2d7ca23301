"""Security fixtures: the REAL server (``tests/server_harness.py``) serving ``tiny_checkpoint``
as model ``toy``; ``server_factory`` starts servers for one test and stops them after it.

Tests that start servers are marked ``slow``; the unit-level fuzzing and scans are not.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from server_harness import ServerFactory, make_repository

MODEL = "toy"
#: Modules here that start no server.
UNIT_MODULES = {"test_fuzz_decoders.py", "test_package_scan.py"}


@pytest.fixture(scope="session")
def security_repository(tmp_path_factory: pytest.TempPathFactory, tiny_checkpoint: Path) -> Path:
    return make_repository(tmp_path_factory.mktemp("security"), tiny_checkpoint, MODEL)


@pytest.fixture
def server_factory(security_repository: Path, tmp_path: Path) -> Iterator[ServerFactory]:
    factory = ServerFactory(security_repository, tmp_path)
    try:
        yield factory
    finally:
        factory.close()


@pytest.fixture(scope="module")
def module_server_factory(
    security_repository: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerFactory]:
    factory = ServerFactory(security_repository, tmp_path_factory.mktemp("security-servers"))
    try:
        yield factory
    finally:
        factory.close()


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        path = Path(item.fspath)
        if here in path.parents and path.name not in UNIT_MODULES:
            item.add_marker(pytest.mark.slow)
        if here in path.parents:
            # websockets 17 warns when connect() is not used as a context manager.
            item.add_marker(
                pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")
            )
