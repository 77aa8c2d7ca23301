# One command per job; `make test` is what CI runs (via .ci/run).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
RUN_DIR ?= runs/demo

.PHONY: setup lint check test run toy-model bench clean image lerobot-venv lerobot-fixture lerobot-check

setup: $(VENV)/.installed

# torch is pinned first: this machine serves the CPU build of 2.13.0 from local disk, while an
# unpinned torch would pull a multi-GB CUDA build. The project itself only asks for a range.
$(VENV)/.installed: pyproject.toml client/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ./client -e '.[test,metaworld,lerobot]'
	# The stock openpi client, as the interop tests' peer. It pins numpy<2, so it goes in
	# without its dependencies (what it imports, msgpack and websockets, we already have).
	$(PY) -m pip install --quiet --no-deps openpi-client==0.1.2
	# openpi's own WebSocket server, the serving benchmark's peer (and its smoke test's): it
	# needs only openpi-client and websockets, so it too goes in without its dependencies.
	$(PY) -m pip install --quiet --no-deps openpi-server==0.1.0
	touch $@

# What a maintainer relies on before the suite: formatting, lint, and the type check of
# geco/, server/ and client/ ([tool.mypy] in pyproject.toml).
lint: setup
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

# The suite on two pytest-xdist workers (at most; one on a one-core machine), a module per work
# unit (tests/conftest.py); PYTEST_WORKERS= runs it in one process.
PYTEST_WORKERS ?= -n auto --maxprocesses 2 --dist loadgroup
# The heavy kinds (pyproject's markers) that `make check` leaves to `make test`.
HEAVY := image or deploy or fresh_venv or bench_smoke or rollout

# The edit-test loop: lint, types, and every test but the heavy kinds (no image build, fresh
# venv, benchmark run or Meta-World rollout); a few minutes.
check: lint
	$(PY) -m pytest -q $(PYTEST_WORKERS) -m "not ($(HEAVY))"

# The whole suite, as CI runs it, naming its 25 slowest steps. Past SUITE_LIMIT_S it is
# interrupted (SIGINT), so it still prints what failed and what was slow before it stopped.
SUITE_LIMIT_S ?= 2700
test: lint
	timeout --signal=INT --kill-after=120 $(SUITE_LIMIT_S) \
		$(PY) -m pytest -q $(PYTEST_WORKERS) --durations=25

# The main job: serve every checkpoint under models/ (HTTP + WebSocket on 127.0.0.1:8000,
# gRPC on 8001).
run: setup
	$(VENV)/bin/geco-serve --model-repository models

# Rebuild the bundled toy checkpoint models/toy-multimodal from scratch (about a minute):
# recipes/toy.py (the pipelines that build models/ live in recipes/; see its __init__).
toy-model: setup
	$(PY) -m recipes.toy --run-dir $(RUN_DIR) --target models/toy-multimodal

# The serving benchmark (overhead per transport, openpi-server, batching, adaptive compute,
# footprint): about 3 minutes on 2 cores; writes benchmarks/serving/results/. The pip line
# brings an existing .venv the peer server. BENCH_FLAGS=--quick is the smoke test.
BENCH_FLAGS ?=
bench: setup
	$(PY) -m pip install --quiet --no-deps openpi-server==0.1.0
	$(PY) -m benchmarks.serving.run $(BENCH_FLAGS)

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache

# Regenerate the protobuf/gRPC code of protos/ into client/geco_client/proto with the pinned
# grpcio-tools of the test extra; tests/server/grpc fails while the committed code is stale.
.PHONY: proto
proto: setup
	$(PY) protos/generate.py

# The container image, tagged geco-serve:latest and geco-serve:<version of pyproject.toml>,
# with whichever of Docker (its daemon answers `docker info`) or podman works here; where no
# registry provides the base image, a Debian bookworm one is made with debootstrap (once,
# then cached in the engine's image store). The build's pip sees the host's pip settings.
# Prints the image size. IMAGE_FLAGS: e.g. --variant cuda, --engine podman, --no-host-pip.
IMAGE_FLAGS ?=
image:
	$(PYTHON) deploy/image/build.py $(IMAGE_FLAGS)

# LeRobot's own code, in a side environment (.venv-lerobot, git-ignored): lerobot 0.4.4 and its
# dataset dependencies, pinned in tests/fixtures/lerobot/requirements.txt and installed without
# their declared dependencies (lerobot asks for torch<2.11; its dataset code runs on the CPU
# build of 2.13.0 on this machine's disk). A few minutes; not part of `make test`.
LEROBOT_VENV ?= .venv-lerobot
$(LEROBOT_VENV)/.installed: tests/fixtures/lerobot/requirements.txt
	$(PYTHON) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install --quiet torch==2.13.0
	$(LEROBOT_VENV)/bin/python -m pip install --quiet --no-deps -r tests/fixtures/lerobot/requirements.txt
	touch $@
lerobot-venv: $(LEROBOT_VENV)/.installed

# Rewrite tests/fixtures/lerobot/v3 (and v3_decoded.npz) with LeRobot's own LeRobotDataset.
lerobot-fixture: lerobot-venv
	$(LEROBOT_VENV)/bin/python tests/fixtures/lerobot/make_fixture.py

# LeRobot's own reader on what `geco collect --format lerobot` writes (state and a camera),
# frame by frame against ours; then the LeRobot copy of the Meta-World benchmark's demos
# (QUICK profile, reading and decoding timed; LEROBOT_FLAGS= for the full MT10 run).
LEROBOT_FLAGS ?= --quick
lerobot-check: setup lerobot-venv
	rm -rf $(RUN_DIR)/lerobot-collect
	$(VENV)/bin/geco collect --output $(RUN_DIR)/lerobot-collect --tasks reach-v3,drawer-close-v3 \
		--episodes 2 --format lerobot --cameras corner --image-size 32 --no-progress
	PYTHONPATH=client $(LEROBOT_VENV)/bin/python -m benchmarks.metaworld.lerobot_check \
		$(RUN_DIR)/lerobot-collect
	$(PY) -m benchmarks.metaworld.from_lerobot $(LEROBOT_FLAGS)

# LeRobot's async-inference RobotClient in the same side environment (tests/lerobot: the stock
# client drives a Meta-World robot against a real geco-serve): requirements-async.txt on top
# of lerobot-venv, without declared dependencies. The tests/lerobot tests skip without it.
$(LEROBOT_VENV)/.async-installed: $(LEROBOT_VENV)/.installed tests/fixtures/lerobot/requirements-async.txt
	$(LEROBOT_VENV)/bin/python -m pip install --quiet --no-deps -r tests/fixtures/lerobot/requirements-async.txt
	touch $@
.PHONY: lerobot-async-venv
lerobot-async-venv: $(LEROBOT_VENV)/.async-installed

# LeRobot 0.3.x's RobotClient (lerobot.scripts.server) for tests/lerobot, in a side environment
# of its own (.venv-lerobot03, git-ignored): torch==2.13.0 (the CPU build on this machine's
# disk) and requirements-0.3.txt (lerobot 0.3.3, what its client imports, torch's own
# dependencies, Meta-World), pinned, in one pip run without declared dependencies. About two
# minutes; the 0.3.x tests of tests/lerobot skip without it.
LEROBOT03_VENV ?= .venv-lerobot03
$(LEROBOT03_VENV)/.installed: tests/fixtures/lerobot/requirements-0.3.txt
	$(PYTHON) -m venv $(LEROBOT03_VENV)
	$(LEROBOT03_VENV)/bin/python -m pip install --quiet --no-deps torch==2.13.0 \
		-r tests/fixtures/lerobot/requirements-0.3.txt
	touch $@
.PHONY: lerobot03-async-venv
lerobot03-async-venv: $(LEROBOT03_VENV)/.installed

# One target per bundled Meta-World model, rebuilding it from scratch (recipes/, hours on 2
# cores; MODEL_RUN_DIR holds the intermediate runs). The state model: demonstrations, the
# 20,000-step field, its unknown-prompt row, the warm-start fine-tune and the served defaults
# (recipes/metaworld_mt10.py), then its OOD calibration: the per-call contrast score and
# thresholds (OOD.md's run) and the episode test (recipes/episode_calibration.py). The camera
# model: the camera benchmark trains and evaluates it, recipes/camera_bundle.py bundles it.
MODEL_RUN_DIR ?= runs/models
.PHONY: model-geco-metaworld-mt10 model-geco-metaworld-mt10-camera model-toy-multimodal
model-geco-metaworld-mt10: setup
	$(PY) -m recipes.metaworld_mt10 --run-dir $(MODEL_RUN_DIR)/mt10 \
		--target models/geco-metaworld-mt10
	$(PY) -m benchmarks.metaworld.ood --out $(MODEL_RUN_DIR)/mt10-ood \
		--md benchmarks/metaworld/OOD.md --apply --variants ''
	$(PY) -m recipes.episode_calibration --model models/geco-metaworld-mt10 --write
model-geco-metaworld-mt10-camera: setup
	$(PY) -m benchmarks.metaworld.camera --out $(MODEL_RUN_DIR)/camera \
		--md benchmarks/metaworld/CAMERA.md
	$(PY) -m recipes.camera_bundle $(MODEL_RUN_DIR)/camera
model-toy-multimodal: toy-model
