"""SIGINT and SIGTERM stop every long-running command within 1 s in every state, with the
documented exit code; ``--duration`` is honoured in every state.

States: opening (the Zenoh session against an endpoint nobody answers on, long --timeout),
connected and waiting (for a reply, for poses, for datagrams), streaming. Each command is a
real process; the time is measured from the signal to the exit, under a deadline.
"""

from __future__ import annotations

import signal
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import orjson
import pytest
import zenoh

from support.cli import CliProcess, stopped_within
from support.mimic import MimicService
from support.sessions import Collector, SessionFactory, free_port, tcp_endpoint
from tracker_homing.sim.simulator import SimulatedTracker
from tracker_homing.wire.mavlink_codec import encode_raw_pose

SIGNALS = [signal.SIGINT, signal.SIGTERM]
SIG_IDS = ["SIGINT", "SIGTERM"]
OPENING = "opening a Zenoh session"


@pytest.fixture
def procs() -> Iterator[list[CliProcess]]:
    """CLI processes started by a test, killed if it leaves them running."""
    started: list[CliProcess] = []
    yield started
    for cli in started:
        cli.kill()


def _start(procs: list[CliProcess], *args: str) -> CliProcess:
    cli = CliProcess(*args)
    procs.append(cli)
    return cli


@pytest.fixture
def peer(zsession: SessionFactory) -> tuple[str, zenoh.Session]:
    """A peer session listening on a free port: (its endpoint, the session)."""
    endpoint = tcp_endpoint(free_port())
    return endpoint, zsession("peer", listen=[endpoint])


def _dead() -> str:
    return tcp_endpoint(free_port())


# ---------------------------------------------------------------------- opening
OPENING_CASES: list[tuple[list[str], int]] = [
    (["status"], 3),
    (["teach"], 3),
    (["sim", "goto", "0", "0", "0"], 3),
    (["watch"], 0),
    (["mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0"], 0),
    (["feed", "mocap", "--system", "mock", "--body", "tool=vive1"], 0),
]


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
@pytest.mark.parametrize(
    ("argv", "code"), OPENING_CASES, ids=[" ".join(a) for a, _ in OPENING_CASES]
)
def test_client_commands_stop_while_opening(
    argv: list[str], code: int, sig: int, procs: list[CliProcess]
) -> None:
    cli = _start(procs, "-v", *argv, "--connect", _dead(), "--timeout", "60")
    cli.wait_stderr(OPENING)
    stopped_within(cli, sig, code)


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_sim_stops_while_waiting_for_its_router(sig: int, procs: list[CliProcess]) -> None:
    cli = _start(procs, "-v", "sim", "--mode", "client", "--connect", _dead())
    cli.wait_stderr(OPENING)
    stopped_within(cli, sig, 0)


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_serve_stops_while_waiting_for_its_router(
    sig: int, procs: list[CliProcess], tmp_path: Path
) -> None:
    cli = _start(
        procs,
        *("-v", "serve", "--mode", "client", "--connect", _dead()),
        *("--calibration-path", str(tmp_path / "{id}.json")),
    )
    cli.wait_stderr("opening a Zenoh session")
    stopped_within(cli, sig, 0)


# ---------------------------------------------------------------------- connected, waiting
@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_a_quick_command_waiting_for_its_reply_stops(
    sig: int, peer: tuple[str, zenoh.Session], procs: list[CliProcess]
) -> None:
    endpoint, session = peer
    with MimicService(session, hold=True) as mimic:
        cli = _start(procs, "status", "--connect", endpoint, "--timeout", "60")
        mimic.wait_for("status")
        stopped_within(cli, sig, 3)
        assert "interrupted while waiting for the reply to status" in cli.stderr_tail()


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_a_held_teach_is_cancelled_on_a_signal(
    sig: int, peer: tuple[str, zenoh.Session], procs: list[CliProcess]
) -> None:
    endpoint, session = peer
    with MimicService(session, hold=True) as mimic:
        cli = _start(procs, "teach", "--connect", endpoint, "--timeout", "60")
        mimic.wait_for("teach")
        stopped_within(cli, sig, 1)  # the cancelled reply: refused
        _, stdout, stderr = cli.finish()
        assert orjson.loads(stdout)["error"] == "cancelled", stdout
        assert "interrupted: sent cancel (cancelled teach)" in stderr
        assert "teach cancelled" in stderr
        assert len(mimic.received("cancel")) == 1


def test_a_held_teach_without_a_cancel_reply_stops_with_3(
    peer: tuple[str, zenoh.Session], procs: list[CliProcess]
) -> None:
    endpoint, session = peer
    with MimicService(session, hold=True, answer_cancel=False) as mimic:
        cli = _start(procs, "teach", "--connect", endpoint, "--timeout", "60")
        mimic.wait_for("teach")
        stopped_within(cli, signal.SIGINT, 3)
        _, stdout, stderr = cli.finish()
        assert stdout == "" and "sent cancel, which got no reply either" in stderr
        mimic.wait_for("cancel")


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_watch_waiting_for_poses_stops(
    sig: int, peer: tuple[str, zenoh.Session], procs: list[CliProcess]
) -> None:
    endpoint, session = peer
    with MimicService(session):  # a service for vive1 that publishes no pose
        cli = _start(procs, "watch", "--connect", endpoint)
        cli.wait_stdout("waiting for tracker/vive1/homed")
        stopped_within(cli, sig, 0)


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_bridge_waiting_for_datagrams_stops(
    sig: int, peer: tuple[str, zenoh.Session], procs: list[CliProcess]
) -> None:
    endpoint, _ = peer
    cli = _start(
        procs, "mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0", "--connect", endpoint
    )
    cli.wait_stderr("bridging")
    stopped_within(cli, sig, 0)


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_serve_waiting_for_samples_stops(sig: int, procs: list[CliProcess], tmp_path: Path) -> None:
    cli = _start(
        procs,
        *("serve", "--listen", tcp_endpoint(free_port())),
        *("--calibration-path", str(tmp_path / "{id}.json")),
    )
    cli.wait_stderr(" under ")
    stopped_within(cli, sig, 0)


# ---------------------------------------------------------------------- streaming
def _publish_poses(session: zenoh.Session, stop: threading.Event) -> None:
    publisher = session.declare_publisher("tracker/vive1/homed")
    seq = 0
    while not stop.wait(0.01):
        seq += 1
        pose = {
            "tracker": "vive1",
            "seq": seq,
            "stamp": time.time(),
            "frame": "homed",
            "position": {"x": 0.1, "y": 0.2, "z": 0.3},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "rotmat": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
            "zyx_deg": [0.0, 0.0, 0.0],
            "home_done": True,
            "zero_done": False,
            "teach_point_order": 3,
            "waiting_for_avg": False,
            "frame_valid": True,
        }
        publisher.put(orjson.dumps(pose))
    publisher.undeclare()


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_watch_streaming_stops(
    sig: int, peer: tuple[str, zenoh.Session], procs: list[CliProcess]
) -> None:
    endpoint, session = peer
    stop = threading.Event()
    publisher = threading.Thread(target=_publish_poses, args=(session, stop))
    publisher.start()
    try:
        with MimicService(session):  # answers status: a service owns vive1
            cli = _start(procs, "watch", "--connect", endpoint)
            line = cli.wait_stdout(r"vive1 homed .* x +100\.00 y +200\.00 z +300\.00 mm")
            assert "[H-3-]" in line
            stopped_within(cli, sig, 0)
    finally:
        stop.set()
        publisher.join(10)


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_bridge_streaming_stops(
    sig: int, peer: tuple[str, zenoh.Session], procs: list[CliProcess]
) -> None:
    endpoint, session = peer
    cli = _start(
        procs, "mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0", "--connect", endpoint
    )
    host, port = cli.wait_stderr(r"bound [0-9.]+:\d+").split("bound ")[1].split(",")[0].split(":")
    stop = threading.Event()

    def send() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            usec = 1
            while not stop.wait(0.005):
                usec += 5000
                frame = encode_raw_pose((0.1, 0.2, 0.3), (1.0, 0.0, 0.0, 0.0), usec, "rexygen")
                sock.sendto(frame, (host, int(port)))

    sender = threading.Thread(target=send)
    with Collector(session, "tracker/vive1/raw") as raw:
        sender.start()
        try:
            raw.wait_for(20, timeout_s=20.0)
            stopped_within(cli, sig, 0)
        finally:
            stop.set()
            sender.join(10)
    assert raw.values()[0]["position"] == pytest.approx({"x": 0.1, "y": 0.2, "z": 0.3})


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_sim_streaming_stops(
    sig: int, peer: tuple[str, zenoh.Session], procs: list[CliProcess]
) -> None:
    endpoint, session = peer
    with Collector(session, "tracker/vive1/raw") as raw:
        cli = _start(procs, "sim", "--connect", endpoint, "--rate", "500")
        raw.wait_for(50, timeout_s=20.0)
        stopped_within(cli, sig, 0)


@pytest.mark.parametrize("sig", SIGNALS, ids=SIG_IDS)
def test_serve_streaming_stops(
    sig: int, procs: list[CliProcess], tmp_path: Path, zsession: SessionFactory
) -> None:
    endpoint = tcp_endpoint(free_port())
    cli = _start(
        procs, "serve", "--listen", endpoint, "--calibration-path", str(tmp_path / "{id}.json")
    )
    cli.wait_stderr(" under ")
    session = zsession("client", connect=[endpoint])
    with (
        Collector(session, "tracker/vive1/homed") as homed,
        SimulatedTracker(session, "vive1", rate_hz=500.0),
    ):
        homed.wait_for(50, timeout_s=20.0)
        stopped_within(cli, sig, 0)


# ---------------------------------------------------------------------- --duration
DURATION_CASES: list[tuple[list[str], bool, int]] = [
    (["watch"], False, 3),
    (["watch"], True, 0),
    (["mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0"], False, 3),
    (["mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0"], True, 0),
    (["feed", "mocap", "--system", "mock", "--body", "tool=vive1"], False, 3),
    (["feed", "mocap", "--system", "mock", "--body", "tool=vive1"], True, 0),
    (["sim", "--mode", "client"], False, 3),
    (["sim"], True, 0),
]


@pytest.mark.parametrize(
    ("argv", "reachable", "code"),
    DURATION_CASES,
    ids=[f"{' '.join(a)} {'connected' if r else 'unreachable'}" for a, r, _ in DURATION_CASES],
)
def test_duration_is_honoured_connected_or_not(
    argv: list[str], reachable: bool, code: int, peer: tuple[str, zenoh.Session]
) -> None:
    endpoint = peer[0] if reachable else _dead()
    timeout = [] if argv[0] == "sim" else ["--timeout", "60"]
    with MimicService(peer[1]):  # watch, once connected, waits only for a served tracker
        cli = CliProcess("-v", *argv, "--connect", endpoint, *timeout, "--duration", "1")
        try:
            cli.wait_stderr(OPENING)
            opening = time.monotonic()
            got, _, stderr = cli.finish(30.0)
            took = time.monotonic() - opening
        finally:
            cli.kill()
    print(f"{' '.join(argv)}: exit {got} {took:.2f} s after opening (--duration 1)")
    assert got == code, stderr
    assert took < 1.0 + 2.0  # the duration, then the interpreter's exit (about 0.4 s)
    if not reachable:
        assert "cannot reach Zenoh" in stderr
