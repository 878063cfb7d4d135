# Set-up and the two commands of the README. Everything lives in .venv, created here.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# A machine without an NVIDIA driver gets this pinned CPU build of torch first, so nothing pulls a multi-GB CUDA
# build; add pip options (e.g. an index of CPU wheels) with TORCH_PIP_ARGS.
TORCH_CPU ?= torch==2.13.0
TORCH_PIP_ARGS ?=

.PHONY: setup test demo info lint interop

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/install_system_deps.sh
	bash scripts/install_system_deps.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	if ! command -v nvidia-smi >/dev/null 2>&1; then \
		$(BIN)/python -m pip install --quiet $(TORCH_PIP_ARGS) "$(TORCH_CPU)"; fi
	$(BIN)/python -m pip install --quiet -e ".[dev,libero]"
	touch $@

lint: setup
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

# two test processes of one thread each, a whole file at a time in the order tests/conftest.py gives (slowest first)
TEST_WORKERS ?= 2
test: lint
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

# the main job: the embedded MetaWorld benchmark end to end (about 20 minutes on 2 CPU cores); DEMO_ARGS for flags
DEMO_ARGS ?=
demo: setup
	$(BIN)/enfold demo $(DEMO_ARGS)

info: setup
	$(BIN)/enfold info

# enfold against the real lerobot 0.7.1 (tests/interop), in its own environment outside the clone
# (scripts/interop_env.sh: ~/.cache/enfold/interop-venv, built when missing: 160 s and 6.7 GB here, torch 2.14.1 from
# PyPI); not part of `make test`, which must not download lerobot's torch
interop: setup
	$(eval INTEROP_VENV := $(shell bash scripts/interop_env.sh))
	ENFOLD_PYTHON=$(abspath $(BIN)/python) PYTHONPATH=$(abspath src):$(abspath plugins/lerobot_policy_enfold/src) \
		$(INTEROP_VENV)/bin/python -m pytest -q -p no:cacheprovider tests/interop
