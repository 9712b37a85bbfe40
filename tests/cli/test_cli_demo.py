"""`make demo` runs on a port of its own and never commands a service it did not start."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from support.service import ServiceProcess
from support.sessions import free_port, get_json_when_ready, open_session
from tracker_homing.sim.demo import DemoFailed, demo_service

DEMO = [sys.executable, "-m", "tracker_homing.sim.demo"]
OLD_DEFAULT_PORT = 7447
REPO = Path(__file__).resolve().parents[2]


def _run_demo(*args: str, env: dict[str, str] | None = None) -> tuple[int, str, str]:
    done = subprocess.run(
        [*DEMO, *args],
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
        env={**os.environ, **(env or {})},
    )
    return done.returncode, done.stdout, done.stderr


def _assert_demo_passed(code: int, stdout: str, stderr: str) -> None:
    assert code == 0, stderr
    assert "P3 stored; homing done" in stdout and "service stopped (exit code 0)" in stdout
    assert "tcp/127.0.0.1:7447" not in stdout + stderr


@pytest.fixture
def silent_listener() -> Iterator[socket.socket]:
    """A process-local TCP listener on 7447 that accepts nothing and sends nothing."""
    listener = socket.socket()
    try:
        listener.bind(("127.0.0.1", OLD_DEFAULT_PORT))
    except OSError:
        listener.close()
        pytest.skip("port 7447 is taken by something else on this machine")
    listener.listen()
    listener.setblocking(False)
    yield listener
    listener.close()


def test_demo_passes_while_something_silent_holds_7447(silent_listener: socket.socket) -> None:
    _assert_demo_passed(*_run_demo())
    with pytest.raises(BlockingIOError):  # nobody even tried to connect there
        silent_listener.accept()


def test_demo_never_commands_another_service_on_7447(tmp_path: Path) -> None:
    try:
        other = ServiceProcess(tmp_path, port=OLD_DEFAULT_PORT).start()
    except AssertionError:
        pytest.skip("port 7447 is taken by something else on this machine")
    try:
        _assert_demo_passed(*_run_demo())
        with open_session("client", connect=[other.endpoint]) as session:
            [(ok, status)] = get_json_when_ready(session, "tracker/vive1/status")
    finally:
        other.stop()
    assert ok and status["teach_point_order"] == 0 and status["home_done"] is False
    assert status["last_result"] is None and status["last_error"] is None
    assert status["samples"]["accepted"] == 0
    assert not [line for line in other.lines if "teach" in line or "reset" in line]


def test_the_demo_ignores_an_endpoint_exported_for_the_client_commands(tmp_path: Path) -> None:
    """TRACKER_HOMING_CONNECT names another service: the demo's service must not join it."""
    with ServiceProcess(tmp_path) as other:
        code, stdout, stderr = _run_demo(env={"TRACKER_HOMING_CONNECT": other.endpoint})
        _assert_demo_passed(code, stdout, stderr)
        with open_session("client", connect=[other.endpoint]) as session:
            [(ok, status)] = get_json_when_ready(session, "tracker/vive1/status")
    assert ok and status["teach_point_order"] == 0 and status["last_result"] is None
    assert not [line for line in other.lines if "teach" in line or "reset" in line]


def test_a_service_that_does_not_start_fails_the_demo_in_one_line(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        with pytest.raises(DemoFailed) as caught, demo_service(tmp_path, endpoint):
            pytest.fail("the demo went on with a service that did not start")
    message = str(caught.value)
    assert message.startswith(f"the service on {endpoint} did not start: tracker-homing: ")
    assert "cannot listen there" in message and "\n" not in message


def test_the_demo_runs_on_the_port_it_is_given() -> None:
    port = free_port()
    code, stdout, stderr = _run_demo("--port", str(port))
    _assert_demo_passed(code, stdout, stderr)
    assert f"service (peer, tcp/127.0.0.1:{port})" in stdout


@pytest.mark.parametrize("port", ["0", "65536", "http"])
def test_a_bad_demo_port_is_one_line_and_exit_2(port: str) -> None:
    code, stdout, stderr = _run_demo("--port", port)
    assert (code, stdout) == (2, "")
    assert stderr == f"tracker-homing demo: --port: must be a TCP port 1 … 65535 (got {port!r})\n"


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_demo_takes_demo_port_as_a_variable_or_from_the_environment() -> None:
    def demo_line(*args: str, env: dict[str, str] | None = None) -> str:
        done = subprocess.run(
            ["make", "-n", "-C", str(REPO), "demo", *args],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
            env=env,
        )
        [line] = [x for x in done.stdout.splitlines() if "tracker_homing.sim.demo" in x]
        return line.strip()

    assert demo_line("DEMO_PORT=7500").endswith("tracker_homing.sim.demo --port 7500")
    env = {"PATH": "/usr/bin:/bin", "DEMO_PORT": "7501"}
    assert demo_line(env=env).endswith("tracker_homing.sim.demo --port 7501")
    assert demo_line(env={"PATH": "/usr/bin:/bin"}).endswith("tracker_homing.sim.demo")
