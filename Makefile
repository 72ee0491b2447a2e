# Two entry points for a fresh machine: `make main` and `make test` (.ci/run calls `make test`).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DATA ?= data/small
WORKDIR ?= runs/main
# torch for the HF backends (lvlm, hf_clip) on the host: a CPU build. On a GPU host use TORCH=torch.
TORCH ?= torch==2.13.0

.PHONY: install main test test-fast test-slow test-faults wheels
install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -e ".[test]"
	touch $@

# The run lands in $(WORKDIR) (runs/main of the checkout); main prints its absolute path at the end.
main: install
	@echo "make main: dataset $(DATA), run in $(abspath $(WORKDIR))"
	$(BIN)/python -m experiments.main --data_dir=$(DATA) --workdir=$(WORKDIR)

# The test tiers (docs/design.md, "Test tiers and their times"; tests/conftest.py gives the marks).
# Two pytest workers, each file on one (its module fixtures built once): most of the suite's time
# is single-threaded XLA compilation, so two workers use both cores. The files are handed out in
# the collection's order (tests/conftest.py's COSTLIEST_FIRST), not xdist's by test count
# (`--no-loadscope-reorder`: pytest-xdist 3.8).
PYTEST = $(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

# Everything but the slow and fault tiers (.ci/run: then test-slow).
test: install
	$(PYTEST) --durations=25 -m "not slow and not faults" tests

# A unit test of every module and the training loop's logic on a fake env: minutes.
test-fast: install
	$(PYTEST) --durations=10 -m "fast" tests

# Subprocesses, notebooks, benchmarks, profiles, whole jobs, tests over ~20 s of their own.
test-slow: install
	$(PYTEST) --durations=25 -m "slow and not faults" tests

# The fault-injection tier (docs/reliability.md): whole runs killed and resumed, minutes each.
test-faults: install
	$(BIN)/python -m pytest -q -m faults tests/test_reliability.py

wheels:
	bash scripts/fetch_wheels.sh
