# Two commands for a newcomer: `make demo` and `make test`. Both create .venv when needed.
PYTHON ?= python3
DEMO_PORT ?=
CONSOLE_ARGS ?=
BENCH_ARGS ?=
SOAK_ARGS ?=
UV_VERSION ?= 0.13.8
ZENOH_CLI_VERSION ?= 0.7.0
CACHE   ?= $(or $(TRACKER_HOMING_CACHE),$(HOME)/.cache/tracker-homing)
VENV    := .venv
BIN     := $(VENV)/bin
RUNTIME := $(VENV)/.runtime
STAMP   := $(VENV)/.installed
ZENOH_CLI := $(CACHE)/zenoh-cli-$(ZENOH_CLI_VERSION)
NATIVE  := $(VENV)/.native
# cargo >= 1.85 (rustup's, also when ~/.cargo/bin is not on PATH): the native kernel is built.
CARGO   ?= $(or $(shell command -v cargo 2>/dev/null),$(wildcard $(HOME)/.cargo/bin/cargo))
CARGO_OK := $(shell v=$$($(CARGO) --version 2>/dev/null | cut -d' ' -f2); \
	[ -n "$$v" ] && printf '1.85.0\n%s\n' "$$v" | sort -V -C && echo yes)
# The service tests that the second kernel runs too (the first run takes the native one when
# it is built): those of the sample path, its listeners (MAVLink, ROS 2), reference and fuzz.
KERNEL_TESTS ?= tests/service/test_service_kernel.py tests/service/test_service_homing.py \
	tests/service/test_service_bad_input.py tests/service/test_service_feed.py \
	tests/service/test_service_trust.py tests/service/test_service_multi.py \
	tests/service/test_mavlink_service.py tests/service/test_ros2_service.py \
	tests/io/test_tracker_server.py tests/robust/test_robust_fuzz.py

.PHONY: demo console worked-session test lint typecheck pytest test-ui screenshots bench \
	bench-core soak schemas lock test-docker test-interop native clean

# Two stamps: the runtime dependencies (enough for `make demo`), and the test extras on top
# (everything else). Each is redone when it is missing or older than pyproject.toml, so
# `make demo` after `make test` installs nothing and `make test` after `make demo` adds the
# extras only.
$(RUNTIME): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(RUNTIME)

$(STAMP): $(RUNTIME)
	$(BIN)/python -m pip install --quiet -e '.[test,ui-test]'
	touch $(STAMP)

# The demo's service listens on DEMO_PORT of 127.0.0.1 (make variable or environment), else on
# a free port.
demo: $(RUNTIME)
	$(BIN)/python -m tracker_homing.sim.demo $(if $(DEMO_PORT),--port $(DEMO_PORT))

# The operator console with its extra (viser) on http://127.0.0.1:8080, for the service at
# TRACKER_HOMING_CONNECT (default tcp/127.0.0.1:7447); CONSOLE_ARGS for more options.
$(VENV)/.console: $(RUNTIME)
	$(BIN)/python -m pip install --quiet -e '.[console]'
	touch $@

console: $(VENV)/.console
	$(BIN)/tracker-homing console $(CONSOLE_ARGS)

# Runs the README's "A worked homing session" for real (the service, the simulator, every
# command) and rewrites that section with what the commands printed.
worked-session: $(STAMP)
	PYTHONPATH=tests $(BIN)/python -m support.worked_session README.md

# The native kernel (native/, Rust with PyO3) into the venv, built by maturin through pip;
# cargo's output goes to $(CACHE)/cargo-target-native. Optional: without it the service
# runs the pure-Python kernel (docs/native-kernel.md).
$(NATIVE): $(STAMP) native/Cargo.toml native/Cargo.lock native/pyproject.toml $(wildcard native/src/*.rs)
	PATH="$(dir $(CARGO)):$$PATH" CARGO_TARGET_DIR=$(CACHE)/cargo-target-native \
		CARGO_BUILD_JOBS=$${CARGO_BUILD_JOBS:-2} $(BIN)/python -m pip install --quiet ./native
	touch $(NATIVE)

native: $(NATIVE)

# Stages, each with a line saying how long it took (.ci/stage); the native kernel is built
# when cargo >= 1.85 is there, and the tests then run with each kernel.
test: $(STAMP)
	@.ci/stage lint $(MAKE) --no-print-directory lint typecheck
	@$(if $(CARGO_OK),.ci/stage native $(MAKE) --no-print-directory native,\
		echo "native kernel not built (no cargo >= 1.85): the tests run the Python kernel")
	@.ci/stage tests $(MAKE) --no-print-directory pytest

lint: $(STAMP)
	$(BIN)/ruff check service tests bench deploy
	$(BIN)/ruff format --check service tests bench deploy
	$(BIN)/lint-imports
	$(if $(CARGO_OK),cd native && PATH="$(dir $(CARGO)):$$PATH" $(CARGO) fmt --check)

typecheck: $(STAMP)
	$(BIN)/mypy

# pytest-xdist runs the test files in PYTEST_WORKERS processes (default: one per core; 0 runs
# them in this process). Most tests wait on service processes, so two workers on a 2-core
# machine nearly halve the time. --dist loadfile gives each file to one worker, whose tests
# then run in their order: a module fixture is set up once, and the tests of one file never
# race each other for what they share (a port such as the demo tests' 7447, a fixture's files).
PYTEST_WORKERS ?= auto
pytest: $(STAMP)
	$(BIN)/pytest -n $(PYTEST_WORKERS) --dist loadfile --ignore=tests/ui --ignore=tests/interop
	$(if $(wildcard $(NATIVE)),$(BIN)/pytest -n $(PYTEST_WORKERS) --dist loadfile --kernel=python $(KERNEL_TESTS))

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

# Re-pin the image's dependencies (deploy/*.lock) after a change of pyproject.toml (needs PyPI).
lock: $(STAMP)
	$(BIN)/python -m pip install --quiet 'uv==$(UV_VERSION)'
	UV_CACHE_DIR=$(CACHE)/uv $(BIN)/python deploy/lock.py

# Build the image and run the compose stack on a Docker engine (skips when none is reachable).
test-docker: $(STAMP)
	$(BIN)/pytest -s tests/deploy/docker_stack.py

# Against a real zenohd 1.10.2 with its REST plugin (tests/interop): the "Use from any language"
# recipes (docs/any-language.md) run as printed, and ros2-peer, a Rust ROS 2 node, against
# serve --ros2.
# The first run on a machine builds the Rust programs, then zenohd and its plugin, with cargo
# into $(CACHE) (21 minutes on a brand-new 2-core machine doing nothing else, about an hour on
# one busy with other builds); later runs take seconds. Not part of `test`.
test-interop: $(STAMP) $(ZENOH_CLI)/.installed
	tests/interop/build_rust.sh >/dev/null
	set -e; zenohd=$$(tests/interop/zenohd.sh); \
	ZENOHD_DIR=$$zenohd ZENOH_CLI_DIR=$(ZENOH_CLI)/bin $(BIN)/pytest tests/interop

# zenoh-cli for its recipe, in a venv of its own: it brings matplotlib and networkx along.
$(ZENOH_CLI)/.installed:
	rm -rf $(ZENOH_CLI)
	$(PYTHON) -m venv $(ZENOH_CLI)
	$(ZENOH_CLI)/bin/python -m pip install --quiet 'zenoh-cli==$(ZENOH_CLI_VERSION)' 'eclipse-zenoh==1.10.2'
	touch $@

clean:
	rm -rf $(VENV) build dist .pytest_cache .mypy_cache .ruff_cache native/target
