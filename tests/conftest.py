"""Shared pytest fixtures: a Zenoh router subprocess, a session factory, a UDP receiver."""

from __future__ import annotations

import contextlib
import os
import socket
import sys
from collections.abc import Iterator, Sequence
from typing import Any

import pytest
import zenoh
from hypothesis import settings

from support.processes import inside_test_body, kill_leftovers
from support.sessions import Mode, RouterProcess, SessionFactory, open_session

# The service and the client commands read TRACKER_HOMING_* (an endpoint, a Zenoh config, any
# setting): one exported in the shell that runs the tests must not reach their processes.
for _name in [name for name in os.environ if name.upper().startswith("TRACKER_HOMING_")]:
    del os.environ[_name]

KERNEL_ENV = "TRACKER_HOMING_KERNEL"  # io.sample_kernel's, not imported before it is set


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--kernel",
        choices=("auto", "native", "python"),
        default="auto",
        help="the per-sample kernel of the service and of this process (io.sample_kernel): "
        "native requires tracker_homing_native (make native), python forces the reference",
    )


def pytest_configure(config: pytest.Config) -> None:
    if "tracker_homing.io.sample_kernel" in sys.modules:
        raise pytest.UsageError("io.sample_kernel was imported before --kernel was applied")
    os.environ[KERNEL_ENV] = config.getoption("--kernel")


def pytest_report_header(config: pytest.Config) -> str:
    from tracker_homing.io.sample_kernel import KERNEL, KERNEL_ORIGIN

    return f"sample kernel: {KERNEL} ({KERNEL_ORIGIN})"


# Hypothesis fails an example that takes over 200 ms by the clock, not by what it asserts: a
# loaded machine (or the other pytest-xdist worker) stretches any example past that. No
# deadline for every property test, new ones included; tests keep their own other settings.
settings.register_profile("tests", deadline=None)
settings.load_profile("tests")


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Iterator[None]:
    """The processes a test function starts are its own (a fixture's live with the fixture)."""
    with inside_test_body():
        return (yield)


@pytest.fixture(scope="module", autouse=True)
def _no_process_outlives_its_file() -> Iterator[None]:
    """After a test file, SIGKILLs what its test functions started and left running (a test
    that failed before it stopped its process): such a process would load the machine for the
    rest of the run, the other worker's tests included (one feeder of a failed test ran on for
    27 min). Processes of module and session fixtures are not touched: their fixtures end them."""
    yield
    kill_leftovers()


@pytest.fixture
def router() -> Iterator[RouterProcess]:
    """A Zenoh router (separate process) on a free port of 127.0.0.1, stopped after the test."""
    proc = RouterProcess()
    proc.start()
    try:
        yield proc
    finally:
        proc.stop()


@pytest.fixture
def zsession() -> Iterator[SessionFactory]:
    """Factory: ``zsession("client", connect=[router.endpoint])``; sessions close after the test."""
    with contextlib.ExitStack() as stack:

        def factory(
            mode: Mode = "client",
            *,
            listen: Sequence[str] = (),
            connect: Sequence[str] = (),
            **kwargs: Any,
        ) -> zenoh.Session:
            return stack.enter_context(open_session(mode, listen, connect, **kwargs))

        yield factory


@pytest.fixture
def autopilot() -> Iterator[socket.socket]:
    """A UDP socket on a free port of 127.0.0.1 that the test owns (an autopilot's, say)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(15.0)
    yield sock
    sock.close()
