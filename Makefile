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
# in the benchmark grid both PLAS variants' 3 seeds stayed above the data's mean through 20k steps, and
# 3 of the 6 runs fell below it by 30k (benchmarks/README.md, "suite grid").
DEMO_STEPS ?= 10000

.PHONY: demo test install install-dev lint bench clean datasets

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
	$(BIN)/pip install -e ".[dev,robotics,distributed,zoo,export,parquet,peers,track,optimize]"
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

# Speed tables (minutes; run on an idle machine: spinning OpenMP workers are fastest there).
# The score grid's command is in benchmarks/README.md.
bench: $(VENV)/.installed-dev
	OMP_WAIT_POLICY=ACTIVE $(BIN)/python benchmarks/bench_foundation.py
	OMP_WAIT_POLICY=ACTIVE $(BIN)/python benchmarks/bench_plas_speed.py
	OMP_WAIT_POLICY=ACTIVE $(BIN)/python benchmarks/bench_dqs_speed.py | tee benchmarks/results/dqs_speed.md

lint: $(VENV)/.installed-dev
	$(BIN)/python -m ruff check sb3_latent tests benchmarks

clean:
	rm -rf $(VENV) *.egg-info logs
