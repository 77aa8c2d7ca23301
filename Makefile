# One command per job; `make test` is what CI runs (via .ci/run).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
RUN_DIR ?= runs/demo

.PHONY: setup lint test run clean

setup: $(VENV)/.installed

# torch is pinned first: this machine serves the CPU build of 2.13.0 from local disk, while an
# unpinned torch would pull a multi-GB CUDA build. The project itself only asks for a range.
$(VENV)/.installed: pyproject.toml client/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ./client -e '.[test]'
	touch $@

lint: setup
	$(VENV)/bin/ruff check .

test: lint
	$(PY) -m pytest -q

# The main job until the server lands: make a toy dataset, train a GeCO policy on it,
# calibrate its OOD thresholds on held-out episodes and plan with it.
run: setup
	$(VENV)/bin/geco toy-data --output $(RUN_DIR)/data --seed 0
	$(VENV)/bin/geco toy-data --output $(RUN_DIR)/heldout --episodes-per-label 16 --seed 1
	$(VENV)/bin/geco train --data $(RUN_DIR)/data --output $(RUN_DIR)/checkpoint --horizon 8 \
		--steps-per-call 4 --steps 1500 --lr 1e-3 --ema-decay 0.99 --embed-dim 32 \
		--network-config '{"hidden_dim": 128, "depth": 2}'
	$(VENV)/bin/geco calibrate $(RUN_DIR)/checkpoint --data $(RUN_DIR)/heldout
	$(VENV)/bin/geco infer $(RUN_DIR)/checkpoint --data $(RUN_DIR)/heldout --calls 12

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
