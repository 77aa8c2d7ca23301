"""Shared fixtures: a toy dataset, a tiny model config, a tiny trained checkpoint, and the real
server on it.

The first three are session-scoped and built once. Treat them as read-only: a test that changes a
checkpoint (calibration, damage) copies ``tiny_checkpoint`` into its own ``tmp_path`` first
(``shutil.copytree``); ``tiny_config`` is a frozen ``GeCOConfig`` (derive variants with
``model_copy``).

``toy_repository`` holds ``tiny_checkpoint`` as model ``toy``; ``server_factory`` (per test) and
``module_server_factory`` (per module) start real servers on it (``server_harness.py``) and stop
them afterwards:

    def test_x(server_factory):
        srv = server_factory("--batching", "none", "--max-batch-size", "1")
        srv.client().post("/v1/models/toy/infer", json=...)

Two lanes (the Makefile): ``make check`` deselects the heavy kinds (:data:`HEAVY_MARKERS`,
pyproject's markers), ``make test`` runs everything. Both run on pytest-xdist workers with
``--dist loadgroup``: each module is one work unit (its module-scoped servers start once), every
test of the container image shares one unit (one build, on one worker), and under xdist the
units holding heavy tests are handed out first, so the longest ones do not start last.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from server_harness import ServerFactory, make_repository

from geco.config import EncoderConfig, GeCOConfig, MLPConfig
from geco.data import EpisodeDataset
from geco.recipe import config_for_dataset
from geco.toy import make_toy_dataset
from geco.training import TrainConfig, Trainer

# Small tensors: more threads only add scheduling overhead, and CI runners have few cores. A
# pytest-xdist worker takes one, so the workers' threads do not outnumber the cores (oversubscribed,
# torch's idle threads spin for a share of the CPU the servers and the other worker need).
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else 2)

TESTS = Path(__file__).parent
#: Fixtures that start a real server process, a real Prometheus or other Python processes
#: (here, in the folders' conftest files and in modules). A test whose fixture closure holds one
#: is marked ``slow`` (pyproject's marker); a test that starts such processes itself carries
#: ``@pytest.mark.slow`` explicitly. Static tools that answer in well under a second (openssl,
#: hadolint, promtool, kubectl kustomize) do not make a test slow.
PROCESS_FIXTURES = frozenset({
    "server_factory", "module_server_factory",  # here
    "session_factory", "server", "limits_server", "secure_server",  # tests/server
    "default_server",  # tests/integration
    "shared_server", "client_factory", "client_venv",  # tests/client
    "prometheus", "traffic",  # tests/deploy (its `server` too)
    "help_runs",  # tests/method/test_cli.py: `geco --help` in a process per subcommand
})  # fmt: skip
#: Folders whose stock peers (openpi_client, plain websockets clients) may use websockets'
#: deprecated non-context-manager ``connect()``. Our own client (``client/``) must not: its
#: folder is not here, so the warning fails its tests.
STOCK_PEER_FOLDERS = frozenset({"integration", "reliability", "security"})
WEBSOCKETS_CONNECT_WARNING = "ignore:connect\\(\\) must be used:DeprecationWarning"

#: The heavy kinds (pyproject's markers): what ``make check`` deselects.
HEAVY_MARKERS = ("image", "deploy", "fresh_venv", "bench_smoke", "rollout")
#: Fixtures that make a test one of the heavy kinds: a test using one must carry that marker
#: (checked at collection), so no heavy test slips into ``make check`` unmarked.
HEAVY_FIXTURES = {
    "image": "image", "container": "image", "compose_stack": "image",  # tests/deploy
    "client_venv": "fresh_venv",  # tests/client/test_fresh_venv.py
}  # fmt: skip
#: The xdist group of every test that builds or runs the container image.
IMAGE_GROUP = "container-image"

#: The settings ``tiny_checkpoint`` is trained with.
TINY_TRAIN = TrainConfig(steps=5, batch_size=16, progress=False, save_every=100)


@pytest.fixture(scope="session")
def toy_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The toy multimodal dataset folder: 3 labels x 16 episodes x 4 steps, state + prompt."""
    return make_toy_dataset(
        tmp_path_factory.mktemp("data") / "toy", episodes_per_label=16, with_prompt=True
    )


@pytest.fixture(scope="session")
def tiny_config(toy_dataset: Path) -> GeCOConfig:
    """A GeCO config for ``toy_dataset`` with a 1-block, 32-wide MLP, E = 16, T_a = 4."""
    return config_for_dataset(
        EpisodeDataset(toy_dataset),
        network=MLPConfig(hidden_dim=32, depth=1),
        encoder=EncoderConfig(embed_dim=16),
        horizon=4,
        steps_per_call=2,
    )


@pytest.fixture(scope="session")
def tiny_checkpoint(
    tmp_path_factory: pytest.TempPathFactory, toy_dataset: Path, tiny_config: GeCOConfig
) -> Path:
    """A checkpoint folder of ``tiny_config`` trained for 5 steps on ``toy_dataset``.

    Shared by the whole session: copy it before writing into it.
    """
    output = tmp_path_factory.mktemp("checkpoints") / "tiny"
    return Trainer(tiny_config, TINY_TRAIN, EpisodeDataset(toy_dataset), output).run()


@pytest.fixture(scope="session")
def toy_repository(tmp_path_factory: pytest.TempPathFactory, tiny_checkpoint: Path) -> Path:
    """A model repository holding ``tiny_checkpoint`` as model ``toy`` (no train state)."""
    return make_repository(tmp_path_factory.mktemp("toy-repository"), tiny_checkpoint, "toy")


@pytest.fixture
def server_factory(toy_repository: Path, tmp_path: Path) -> Iterator[ServerFactory]:
    """Start servers for one test: ``server_factory("--batching", "none", ...)``."""
    factory = ServerFactory(toy_repository, tmp_path)
    try:
        yield factory
    finally:
        factory.close()


@pytest.fixture(scope="module")
def module_server_factory(
    toy_repository: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServerFactory]:
    """Like ``server_factory``, for servers a whole module shares."""
    factory = ServerFactory(toy_repository, tmp_path_factory.mktemp("servers"))
    try:
        yield factory
    finally:
        factory.close()


# tryfirst: pytest-xdist reads the xdist_group marks in its own hook of the same name.
@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    xdist = config.pluginmanager.hasplugin("xdist")  # it registers the xdist_group mark
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        if PROCESS_FIXTURES & fixtures:
            item.add_marker(pytest.mark.slow)
        path = Path(item.fspath)
        if TESTS in path.parents and path.relative_to(TESTS).parts[0] in STOCK_PEER_FOLDERS:
            item.add_marker(pytest.mark.filterwarnings(WEBSOCKETS_CONNECT_WARNING))
        unmarked = {
            kind for name, kind in HEAVY_FIXTURES.items()
            if name in fixtures and item.get_closest_marker(kind) is None
        }  # fmt: skip
        if unmarked:
            raise pytest.UsageError(
                f"{item.nodeid} uses {sorted(fixtures & set(HEAVY_FIXTURES))}: mark it "
                f"{' and '.join(f'@pytest.mark.{kind}' for kind in sorted(unmarked))}"
            )
        if xdist and item.get_closest_marker("xdist_group") is None:
            group = IMAGE_GROUP if item.get_closest_marker("image") else item.nodeid.split("::")[0]
            item.add_marker(pytest.mark.xdist_group(group))
    if hasattr(config, "workerinput"):  # an xdist worker: the units with heavy tests first
        heavy = {_group(item) for item in items if _is_heavy(item)}
        items.sort(key=lambda item: _group(item) not in heavy)


def _group(item: pytest.Item) -> str:
    mark = item.get_closest_marker("xdist_group")
    if mark is None:
        return "default"
    return str(mark.args[0] if mark.args else mark.kwargs.get("name", "default"))


def _is_heavy(item: pytest.Item) -> bool:
    return any(item.get_closest_marker(kind) is not None for kind in HEAVY_MARKERS)
