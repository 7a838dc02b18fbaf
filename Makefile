# The two set-up commands: `make repro` (the pipeline on the embedded default) and `make test`.
# Both create .venv on first use and install the pinned set from requirements.lock.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
BIN := $(CURDIR)/$(VENV)/bin
STAMP := $(VENV)/.installed

# Offline and quiet for every tool started from here (src/tracklmm/env.py sets the same in Python).
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export HF_HUB_DISABLE_TELEMETRY := 1
export DVC_NO_ANALYTICS := 1
export RAY_USAGE_STATS_ENABLED := 0
export MLFLOW_DISABLE_TELEMETRY := true
export DO_NOT_TRACK := 1
export MPLBACKEND := Agg
export HF_HOME := $(CURDIR)/.cache/huggingface
export TORCH_HOME := $(CURDIR)/.cache/torch
export PATH := $(BIN):$(PATH)

.PHONY: install repro test test-fast rehearsal bench notebooks mlflow-ui mlflow-ui-stop clean-venv

# uv installs the locked set (it unpacks wheels in parallel: seconds where pip took minutes), into a
# venv made by Python itself (pip stays in it, for MLflow's model environments). uv reads no pip
# configuration: tools/pip_sources.py hands it the sources pip is configured with (a machine's
# mirrors, local wheels). The mirrors each hold some versions of a package, so uv may take a version
# from any of them (unsafe-best-match); every version is pinned in the lock. Its cache lives beside
# the venv, so the venv's files are hard links into it. No byte-compiling: Python compiles a module
# when it is first imported.
UV_VERSION := 0.13.8
export UV_CACHE_DIR := $(CURDIR)/.cache/uv
export UV_NO_PROGRESS := 1
$(STAMP): requirements.lock pyproject.toml tools/pip_sources.py
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check uv==$(UV_VERSION)
	$(BIN)/uv pip install --quiet --python $(BIN)/python --index-strategy unsafe-best-match \
		$$($(BIN)/python tools/pip_sources.py) -r requirements.lock
	$(BIN)/uv pip install --quiet --python $(BIN)/python --no-deps -e .
	touch $(STAMP)

install: $(STAMP)

# The outputs go to the DVC remote (.dvc/config): another clone gets them with `dvc pull`.
repro: install
	$(BIN)/dvc repro
	$(BIN)/dvc push
	@cat reports/results.md

# --no-loadscope-reorder: xdist hands out the work in the order tests/conftest.py sets (the tests of
# the background pipeline's trained models late, while it trains), not largest group first.
test: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -n 2 --dist loadgroup --no-loadscope-reorder -rs --durations=15

# The inner loop: every test but the `slow` ones (the trained models, whole pipelines, the
# Ray cluster); `make test` is the whole suite.
test-fast: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n 2 --dist loadgroup --no-loadscope-reorder -rs -m "not slow"

# The paper route end to end on stand-ins in the real formats (tiny widths): dvc repro of the
# real preset in a fresh copy of this checkout under .cache/rehearsal, then its checks.
rehearsal: install
	$(BIN)/python -m tracklmm.rehearsal --work .cache/rehearsal

# Every benchmark figure (bench/README.md) -> bench/results.json + bench/results.md; never a test.
bench: install
	$(BIN)/dvc repro tracking
	$(BIN)/python bench/run_all.py

# Execute both notebooks in place on this checkout's results (after `make repro`).
notebooks: install
	$(BIN)/jupyter execute --inplace notebooks/compare_ablations.ipynb notebooks/inspect_tracks.ipynb

# The MLflow UI on 127.0.0.1 only, in its own process group (stop it with `make mlflow-ui-stop`).
mlflow-ui: install
	mkdir -p mlruns
	setsid $(BIN)/mlflow ui --host 127.0.0.1 --port $${MLFLOW_PORT:-5000} \
		--backend-store-uri sqlite:///$(CURDIR)/mlruns/mlflow.db \
		--default-artifact-root $(CURDIR)/mlruns/artifacts > mlruns/ui.log 2>&1 & echo $$! > mlruns/ui.pid
	@echo "MLflow UI: http://127.0.0.1:$${MLFLOW_PORT:-5000} (log: mlruns/ui.log)"

mlflow-ui-stop:
	-kill -- -$$(cat mlruns/ui.pid) && rm -f mlruns/ui.pid

clean-venv:
	rm -rf $(VENV)
