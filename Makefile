# Two commands for a newcomer: `make demo` and `make test`. Both create .venv when needed.
PYTHON ?= python3
BENCH_ARGS ?=
SOAK_ARGS ?=
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint typecheck pytest test-ui screenshots bench bench-core soak schemas clean

# The environment is rebuilt when it is missing or older than pyproject.toml.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,ui-test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m tracker_homing.sim.demo

test: lint typecheck pytest

lint: $(STAMP)
	$(BIN)/ruff check service tests bench
	$(BIN)/ruff format --check service tests bench

typecheck: $(STAMP)
	$(BIN)/mypy

pytest: $(STAMP)
	$(BIN)/pytest --ignore=tests/ui

# The operator console in headless Chromium (Debian's chromium + chromium-driver).
test-ui: $(STAMP)
	$(BIN)/pytest tests/ui

# docs/console.png, taken by the console's test with a homed simulated tracker.
screenshots: $(STAMP)
	TRACKER_HOMING_SCREENSHOTS=$(CURDIR)/docs $(BIN)/pytest tests/ui -k homes_the_tracker

bench-core: $(STAMP)
	$(BIN)/python bench/bench_core.py

bench: $(STAMP)
	$(BIN)/python bench/bench_service.py $(BENCH_ARGS)

soak: $(STAMP)
	PYTHONPATH=tests $(BIN)/python tests/robust/soak.py $(SOAK_ARGS)

schemas: $(STAMP)
	$(BIN)/python -m tracker_homing.io.schema_files schemas service/tracker_homing/contract/schemas

clean:
	rm -rf $(VENV) build dist .pytest_cache .mypy_cache .ruff_cache
