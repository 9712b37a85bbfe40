"""``TRACKER_HOMING_CONNECT`` and ``TRACKER_HOMING_ZENOH_CONFIG`` set the endpoint and the
Zenoh config once for every client command; a flag wins over its variable; a bad value is
one line naming the variable, exit 2. ``watch`` for a tracker nobody serves says so at once,
as ``status`` does. Real processes throughout: the service, the simulator, the commands."""

from __future__ import annotations

import importlib.util
import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from support.cli import CliProcess, assert_clean_error
from support.mimic import MimicService
from support.service import ServiceProcess
from support.sessions import SessionFactory, free_port, get_json_when_ready, tcp_endpoint

CONNECT = "TRACKER_HOMING_CONNECT"
ZENOH_CONFIG = "TRACKER_HOMING_ZENOH_CONFIG"
OPENING = "opening a Zenoh session"


def _finish(*args: str, env: dict[str, str], timeout_s: float = 60.0) -> tuple[int, str, str]:
    return CliProcess(*args, env=env).finish(timeout_s)


def _doc(stdout: str) -> Any:
    return json.loads(stdout)


class Cell:
    """A real service and a simulator that found it through ``TRACKER_HOMING_CONNECT``."""

    def __init__(self, service: ServiceProcess, sim: CliProcess) -> None:
        self.service = service
        self.sim = sim
        self.env = {CONNECT: service.endpoint}


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    service = ServiceProcess(tmp_path_factory.mktemp("cell")).start()
    sim = CliProcess("sim", "--tracker", "vive1", env={CONNECT: service.endpoint})
    try:
        yield Cell(service, sim)
    finally:
        sim.kill()
        service.stop()


def _samples_accepted(cell: Cell) -> int:
    code, stdout, stderr = _finish("status", "--json", env=cell.env)
    assert code == 0, stderr
    accepted: int = _doc(stdout)["samples"]["accepted"]
    return accepted


def test_every_client_command_reaches_the_service_through_the_variable(cell: Cell) -> None:
    deadline = time.monotonic() + 30.0
    while _samples_accepted(cell) == 0:  # the simulator, too, connected through the variable
        assert time.monotonic() < deadline, "no sample from the simulator within 30 s"
    watch = CliProcess("watch", "--duration", "4", env=cell.env)
    bridge = CliProcess(
        *("mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0", "--duration", "3"), env=cell.env
    )
    replies: dict[str, tuple[int, str, str]] = {}
    for argv in (
        ["calibration"],
        ["export", "--format", "json", "--json"],
        ["cancel"],
        ["sim", "goto", "0", "0", "0"],
        ["teach", "--samples", "20"],
        ["sim", "base", "--translate-mm", "0", "0", "0"],
        ["zero", "--samples", "20"],
        ["verify", "--point", "1", "--samples", "20"],
        ["reset"],
        ["load"],
    ):
        replies[" ".join(argv)] = _finish(*argv, env=cell.env)
    for name, (code, stdout, stderr) in replies.items():
        assert code in (0, 1), (name, code, stderr)  # answered, ok or refused
        doc = _doc(stdout)
        assert isinstance(doc, dict), (name, stdout)
    assert _doc(replies["teach --samples 20"][1])["message"] == "P1 stored; teach P2 next"
    assert _doc(replies["sim goto 0 0 0"][1])["ok"] is True
    assert _doc(replies["reset"][1])["ok"] is True
    assert _doc(replies["load"][1])["command"] == "load"
    code, stdout, stderr = watch.finish()
    assert code == 0, stderr
    assert [line for line in stdout.splitlines() if line.startswith("vive1 raw ")], stdout
    code, _, stderr = bridge.finish()
    assert code == 0 and "bridging udpin:127.0.0.1:0" in stderr, stderr


@pytest.mark.skipif(importlib.util.find_spec("viser") is None, reason="no console extra")
def test_the_console_connects_through_the_variable(cell: Cell) -> None:
    console = CliProcess("console", "--port", str(free_port()), env=cell.env)
    try:
        console.wait_stderr(rf"Zenoh session open \({cell.service.endpoint}\)", timeout_s=60.0)
        console.wait_stderr("console: vive1 served", timeout_s=30.0)
        console.proc.send_signal(signal.SIGINT)
        code, _, stderr = console.finish(30.0)
    finally:
        console.kill()
    assert code == 0, stderr


def test_a_flag_wins_over_its_variable(cell: Cell, tmp_path: Path) -> None:
    dead = tcp_endpoint(free_port())
    code, stdout, stderr = _finish(
        "status", "--json", "--connect", cell.service.endpoint, env={CONNECT: dead}
    )
    assert code == 0 and _doc(stdout)["tracker"] == "vive1", stderr
    code, _, stderr = _finish("status", "--connect", dead, "--timeout", "1", env=cell.env)
    assert code == 3 and f"cannot reach Zenoh at {dead} within 1 s" in stderr, stderr
    good = tmp_path / "client.json5"
    good.write_text(json.dumps({"connect": {"endpoints": [cell.service.endpoint]}}))
    code, stdout, stderr = _finish(
        "status", "--json", "--zenoh-config", str(good), env={ZENOH_CONFIG: str(tmp_path / "no")}
    )
    assert code == 0 and _doc(stdout)["tracker"] == "vive1", stderr


def test_the_zenoh_config_variable_names_the_file(cell: Cell, tmp_path: Path) -> None:
    config = tmp_path / "operator.json5"
    config.write_text(json.dumps({"connect": {"endpoints": [cell.service.endpoint]}}))
    code, stdout, stderr = _finish("status", "--json", env={ZENOH_CONFIG: str(config)})
    assert code == 0 and _doc(stdout)["tracker"] == "vive1", stderr


def test_the_variable_may_be_a_json_list_as_serve_reads_it(cell: Cell) -> None:
    dead = tcp_endpoint(free_port())
    env = {CONNECT: json.dumps([cell.service.endpoint, dead])}
    code, stdout, stderr = _finish("status", "--json", env=env)
    assert code == 0 and _doc(stdout)["tracker"] == "vive1", stderr


BAD_VALUES: list[tuple[list[str], dict[str, str], str]] = [
    (["status"], {CONNECT: "127.0.0.1:7447"}, "TRACKER_HOMING_CONNECT: endpoint '127.0.0.1:7447'"),
    (["teach"], {CONNECT: ""}, "TRACKER_HOMING_CONNECT: endpoint '' names no protocol"),
    (["watch"], {CONNECT: "[tcp/127.0.0.1:7447"}, "TRACKER_HOMING_CONNECT: not a JSON list"),
    (["sim"], {CONNECT: "[3]"}, "TRACKER_HOMING_CONNECT: must be one endpoint or a JSON list"),
    (["sim", "goto", "0", "0", "0"], {CONNECT: "tcp/host"}, "TRACKER_HOMING_CONNECT: endpoint"),
    (["console"], {CONNECT: "udp/x"}, "TRACKER_HOMING_CONNECT: endpoint 'udp/x'"),
    (
        ["mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0"],
        {CONNECT: '["tcp/127.0.0.1:7447", {}]'},
        "TRACKER_HOMING_CONNECT: must be one endpoint or a JSON list",
    ),
    (
        ["feed", "mocap", "--system", "mock", "--body", "a=vive1"],
        {CONNECT: "7447"},
        "TRACKER_HOMING_CONNECT: endpoint '7447' names no protocol",
    ),
    (["verify", "--point", "1"], {ZENOH_CONFIG: "/no/such.json5"}, "/no/such.json5: no such file"),
    (["zero"], {ZENOH_CONFIG: ""}, "TRACKER_HOMING_ZENOH_CONFIG: is empty"),
    (["serve"], {ZENOH_CONFIG: "/no/such.json5"}, "TRACKER_HOMING_ZENOH_CONFIG /no/such.json5"),
    (["serve"], {CONNECT: "tcp/x"}, "TRACKER_HOMING_CONNECT: endpoint 'tcp/x': use tcp/HOST:PORT"),
]


@pytest.mark.parametrize(
    ("argv", "env", "words"), BAD_VALUES, ids=[f"{a[0]} {e}" for a, e, _ in BAD_VALUES]
)
def test_a_bad_value_is_one_line_naming_the_variable_and_exit_2(
    argv: list[str], env: dict[str, str], words: str, tmp_path: Path
) -> None:
    if argv[0] == "serve":
        argv = [*argv, "--calibration-path", str(tmp_path / "{id}.json")]
    code, stdout, stderr = _finish(*argv, env=env)
    assert code == 2, (code, stdout, stderr)
    assert stdout == ""
    assert_clean_error(stderr)
    assert words in stderr and stderr.startswith("tracker-homing"), stderr


def test_serve_takes_one_endpoint_from_the_variable(
    zsession: SessionFactory, tmp_path: Path
) -> None:
    """The variable the client commands read works for serve too (not only a JSON list)."""
    endpoint = tcp_endpoint(free_port())
    session = zsession("peer", listen=[endpoint])
    with ServiceProcess(tmp_path, env={CONNECT: endpoint}):
        [(ok, status)] = get_json_when_ready(session, "tracker/vive1/status")
    assert ok and status["tracker"] == "vive1"


# ---------------------------------------------------------------------- watch
def _watch_exit(*args: str, env: dict[str, str]) -> tuple[int, str, float]:
    """``watch ARGS --timeout 60``: (exit code, stderr, seconds from opening to exit)."""
    cli = CliProcess("-v", "watch", *args, "--timeout", "60", env=env)
    try:
        cli.wait_stderr(OPENING, timeout_s=60.0)
        opening = time.monotonic()
        code, _, stderr = cli.finish(30.0)
    finally:
        cli.kill()
    return code, stderr, time.monotonic() - opening


def test_watch_for_a_tracker_the_service_does_not_serve_says_so_at_once(cell: Cell) -> None:
    code, stderr, took = _watch_exit("--tracker", "vive2", env=cell.env)
    print(f"watch --tracker vive2: exit {code} {took:.2f} s after opening")
    assert code == 1, stderr  # as `status --tracker vive2`: the service refuses
    [line] = [x for x in stderr.splitlines() if x.startswith("tracker-homing:")]
    assert line == (
        "tracker-homing: this service does not serve tracker 'vive2' (it serves vive1)"
    ), stderr
    assert took < 10.0  # not the 60 s --timeout: at once (a loaded machine's startup)


def test_watch_with_no_service_at_all_says_so_at_once(
    zsession: SessionFactory,
) -> None:
    endpoint = tcp_endpoint(free_port())
    zsession("peer", listen=[endpoint])  # reachable, but nothing serves a tracker
    code, stderr, took = _watch_exit(env={CONNECT: endpoint})
    print(f"watch without a service: exit {code} {took:.2f} s after opening")
    assert code == 3, stderr  # as `status`: no reply
    assert "no reply to status of tracker/vive1" in stderr and took < 10.0, stderr


def test_watch_watches_a_tracker_a_service_owns(zsession: SessionFactory) -> None:
    endpoint = tcp_endpoint(free_port())
    session: zenoh.Session = zsession("peer", listen=[endpoint])
    with MimicService(session, tracker="vive2"):
        cli = CliProcess("watch", "--tracker", "vive2", "--duration", "3", env={CONNECT: endpoint})
        code, stdout, stderr = cli.finish(60.0)
    assert code == 0, stderr
    assert "waiting for tracker/vive2/homed" in stdout, stdout
