# Set-up and everyday commands. `make demo` and `make test` are the README's two set-up commands:
# each creates the virtual environment when it is missing, installs what it needs, then runs.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0
# d3rlpy for the peers extra: installed with --no-deps (its requirements pin gymnasium==1.0.0)
D3RLPY_VERSION ?= 2.8.1
# Where a machine without CUDA gets the CPU build of torch when no local wheel is at hand.
TORCH_CPU_INDEX ?= https://download.pytorch.org/whl/cpu
DATASET ?= sb3-latent/hopper/mixed-v0
ALGO ?= plas
# The demo's gradient steps (PLAS: its TD3 stage, after the CVAE's 20k). 10k, not the bundled config's 30k:
# in the suite grid (2026-12-24, PLAS's defaults) all 3 seeds scored above the data's 5.9 at 10k steps
# (31.1, 30.6, 10.5) and at 25k, but seed 0 fell to -0.2 at the last evaluation of 30k
# (benchmarks/README.md, "PLAS on the suite").
DEMO_STEPS ?= 10000

.PHONY: demo test install install-dev lint bench clean datasets test-min

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

# torch first, so the package's `torch` requirement is already met by the right build:
# with CUDA (nvidia-smi present) PyPI's default build; without, a local CPU wheel if pip's
# find-links has one, else PyTorch's CPU index (an unpinned torch would pull a multi-GB CUDA build).
$(VENV)/.torch: | $(BIN)/python
	@if command -v nvidia-smi >/dev/null 2>&1; then \
		$(BIN)/pip install "torch==$(TORCH_VERSION)"; \
	elif $(BIN)/pip install --no-deps --no-index "torch==$(TORCH_VERSION)" >/dev/null 2>&1; then \
		$(BIN)/pip install "torch==$(TORCH_VERSION)"; \
	else \
		$(BIN)/pip install "torch==$(TORCH_VERSION)" --index-url $(TORCH_CPU_INDEX) --extra-index-url https://pypi.org/simple; \
	fi
	touch $@

$(VENV)/.installed: pyproject.toml $(VENV)/.torch
	$(BIN)/pip install -e .
	touch $@

$(VENV)/.installed-dev: pyproject.toml $(VENV)/.torch
	$(BIN)/pip install -e ".[dev,robotics,distributed,zoo,export,parquet,peers,stats,track,optimize]"
	$(BIN)/pip install --no-deps "d3rlpy==$(D3RLPY_VERSION)"
	touch $@ $(VENV)/.installed

install: $(VENV)/.installed
install-dev: $(VENV)/.installed-dev

# The main job: PLAS trained offline on the bundled Hopper dataset (no download), then evaluated.
demo: $(VENV)/.installed
	$(BIN)/sb3-latent train --algo $(ALGO) --dataset $(DATASET) --n-timesteps $(DEMO_STEPS)

# The committed benchmark suites (benchmarks/data/*: arrays, SHA-256-checked) as Minari datasets under
# MINARI_DATASETS_PATH (default ~/.minari/datasets); SUITE=walker2d restores one suite.
datasets: $(VENV)/.installed
	$(BIN)/sb3-latent datasets restore $(if $(SUITE),--suite $(SUITE))

test: $(VENV)/.installed-dev
	$(BIN)/python -m pytest tests

# The lowest versions pyproject.toml declares, tested: a separate venv with torch $(TORCH_VERSION) (a CPU build:
# a local wheel, else PyTorch's CPU index; never the lower bound, which would pull a CUDA build from
# PyPI), then every other direct dependency at exactly its lower bound (.ci/lowest_pins.py), the
# package without its requirements, and a fast part of the suite (no optional extras needed; of the zoo's
# every-config-entry test only the bundled dataset's entries: the others' spaces need the robotics extra).
VENV_MIN ?= .venv-min
MIN_TESTS ?= tests/test_data.py tests/test_from_arrays.py tests/test_import.py tests/test_log_files.py \
	tests/test_latent_wrapper.py tests/test_cvae.py tests/test_diffusion_model.py tests/test_contract.py \
	tests/test_offline.py tests/test_td3bc_iql.py tests/test_dqs.py tests/test_plas.py tests/test_zoo.py tests/test_bad_values.py
$(VENV_MIN)/.installed: pyproject.toml .ci/lowest_pins.py
	rm -rf $(VENV_MIN)
	$(PYTHON) -m venv $(VENV_MIN)
	$(VENV_MIN)/bin/pip install --upgrade pip
	$(VENV_MIN)/bin/pip install --no-deps --no-index "torch==$(TORCH_VERSION)" >/dev/null 2>&1 \
		|| $(VENV_MIN)/bin/pip install "torch==$(TORCH_VERSION)" --index-url $(TORCH_CPU_INDEX) --extra-index-url https://pypi.org/simple
	$(PYTHON) .ci/lowest_pins.py --torch $(TORCH_VERSION) > $(VENV_MIN)/lowest.txt
	$(VENV_MIN)/bin/pip install -r $(VENV_MIN)/lowest.txt "pytest>=8"
	$(VENV_MIN)/bin/pip install --no-deps -e .
	$(VENV_MIN)/bin/pip check
	touch $@

test-min: $(VENV_MIN)/.installed
	@echo "test-min: the lowest versions:" $$(cat $(VENV_MIN)/lowest.txt)
	$(VENV_MIN)/bin/python -m pytest $(MIN_TESTS) -q -p no:cacheprovider -k "not every_config_entry_builds_its_model or sb3-latent"

# Speed tables (minutes; run on an idle machine: spinning OpenMP workers are fastest there).
# The score grid's command is in benchmarks/README.md.
bench: $(VENV)/.installed-dev
	OMP_WAIT_POLICY=ACTIVE $(BIN)/python benchmarks/bench_foundation.py
	OMP_WAIT_POLICY=ACTIVE $(BIN)/python benchmarks/bench_plas_speed.py
	OMP_WAIT_POLICY=ACTIVE $(BIN)/python benchmarks/bench_dqs_speed.py | tee benchmarks/results/dqs_speed.md

lint: $(VENV)/.installed-dev
	$(BIN)/python -m ruff check sb3_latent tests benchmarks

clean:
	rm -rf $(VENV) $(VENV_MIN) *.egg-info logs
