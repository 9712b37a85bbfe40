"""Every user mistake is one line naming the bad input and what to do, and exit 2; an
unreachable endpoint is exit 3 within the command's timeout. Real processes throughout."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from support.cli import CliProcess, assert_clean_error, run
from support.service import ServiceProcess
from support.sessions import free_port, tcp_endpoint
from tracker_homing.io.sessions import OPEN_GRACE_S

BAD_ENDPOINT = "127.0.0.1:7447"


@pytest.fixture
def files(tmp_path: Path) -> dict[str, str]:
    bad_json5 = tmp_path / "bad.json5"
    bad_json5.write_text('{ mode: "clent" }')
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("avg_samples = [\n")
    return {
        "missing": str(tmp_path / "missing.json5"),
        "bad_json5": str(bad_json5),
        "bad_toml": str(bad_toml),
        "cal": str(tmp_path / "{id}.json"),
    }


USAGE_CASES: list[tuple[list[str], str]] = [
    (["status", "--connect", BAD_ENDPOINT], "use tcp/HOST:PORT"),
    (["teach", "--connect", BAD_ENDPOINT], "use tcp/HOST:PORT"),
    (["watch", "--connect", BAD_ENDPOINT], "use tcp/HOST:PORT"),
    (["sim", "--connect", BAD_ENDPOINT], "use tcp/HOST:PORT"),
    (["sim", "goto", "--connect", BAD_ENDPOINT, "0", "0", "0"], "use tcp/HOST:PORT"),
    (["serve", "--connect", BAD_ENDPOINT], "--connect: endpoint '127.0.0.1:7447' names no"),
    (["serve", "--listen", "tcp/127.0.0.1"], "use tcp/HOST:PORT with a port"),
    (
        ["mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0", "--connect", BAD_ENDPOINT],
        "use tcp/HOST:PORT",
    ),
    (["status", "--zenoh-config", "{missing}"], "missing.json5: no such file"),
    (["serve", "--zenoh-config", "{missing}"], "missing.json5: no such file"),
    (["serve", "--zenoh-config", "{bad_json5}"], "not a valid Zenoh config"),
    (["sim", "--zenoh-config", "{bad_json5}"], "not a valid Zenoh config"),
    (["watch", "--zenoh-config", "{bad_json5}"], "not a valid Zenoh config"),
    (["serve", "--config", "{bad_toml}"], "bad.toml: not valid TOML"),
    (["serve", "--config", "{missing}"], "missing.json5: no such file"),
    (["sim", "--rate", "0"], "--rate: must be > 0 (got 0)"),
    (["sim", "--rate", "fast"], "--rate: must be a number (got 'fast')"),
    (["sim", "--noise-mm", "nan"], "--noise-mm: must be finite"),
    (["sim", "--tracker", "a.b"], "--tracker: invalid tracker id 'a.b'"),
    (["sim", "--position-of", "ghost", "0", "0", "0"], "--position-of ghost: not a simulated"),
    (["sim", "--tracker", "a", "--tracker", "b", "--mavlink-out", "udpout:127.0.0.1:9"], "one"),
    (["serve", "--avg-samples", "200000"], "--avg-samples: must be <= 100000 (got 200000)"),
    (["serve", "--loss-timeout-s", "1e-6"], "--loss-timeout-s: must be >= 0.05 (got 1e-6)"),
    (["serve", "--avg-samples", "many"], "--avg-samples: must be a whole number (got many)"),
    (["serve", "--tracker", "a/b"], "--tracker: invalid tracker id 'a/b'"),
    (["serve", "--mode", "clent"], "--mode: invalid choice: 'clent'"),
    (["teach", "--samples", "0"], "--samples: must be >= 1 (got 0)"),
    (["teach", "--timeout", "-1"], "--timeout: must be > 0 (got -1)"),
    (["status", "--timeout", "soon"], "--timeout: must be a number (got 'soon')"),
    (["verify"], "one of the arguments --point --expected is required"),
    (["verify", "--point", "4"], "--point: must be <= 3 (got 4)"),
    (["status", "--tracker", "../etc"], "--tracker: invalid tracker id '../etc'"),
    (["watch", "--tracker", "a b"], "--tracker: invalid tracker id 'a b'"),
    (["sim", "goto", "--tracker", "x.y", "0", "0", "0"], "--tracker: invalid tracker id"),
    (["sim", "goto", "0", "0"], "the following arguments are required"),
    (["sim", "base", "--rotate-deg", "0", "0", "x"], "--rotate-deg: must be a number"),
    (["mavlink-bridge", "--mavlink-in", "bogus"], "udpin"),
    (
        ["serve", "--mavlink-tracker", "1:197=vive9"],
        "--mavlink-tracker 1:197=vive9 names tracker 'vive9', which this service does not serve",
    ),
    (
        ["serve", "--mavlink-out-tracker", "vive9"],
        "--mavlink-out-tracker vive9 names tracker 'vive9', which this service does not serve",
    ),
    (["serve", "--mavlink-tracker", "1:x=vive1"], "--mavlink-tracker: invalid MAVLink tracker"),
    (["serve", "--mavlink-in", "bogus"], "--mavlink-in: invalid MAVLink endpoint 'bogus'"),
    (["serve", "--mavlink-out", "udpout:127.0.0.1:0"], "--mavlink-out: invalid port"),
    (["dance"], "invalid choice: 'dance'"),
    (
        ["feed", "mocap", "--system", "mock", "--body", "a=vive1", "--connect", BAD_ENDPOINT],
        "use tcp/HOST:PORT",
    ),
    (["feed", "mocap", "--system", "mock", "--body", "a"], "--body: 'a' is not NAME=ID"),
    (["feed", "mocap", "--system", "mock", "--body", "a=v", "--prefix", "a/*"], "--prefix"),
    (["feed", "mocap", "--system", "kinect", "--body", "a=v"], "invalid choice: 'kinect'"),
    (["feed", "mocap", "--system", "mock", "--body", "a=v", "--option", "x"], "KEY=VALUE"),
    (["feed", "openvr", "--rate", "0"], "--rate: must be > 0"),
    (["feed", "openvr", "--device", "LHR-1=a", "--device", "LHR-1=b"], "given twice"),
    (["watch", "--jitter", "1"], "--jitter: must be >= 2"),
    (["pivot", "--samples", "5"], "--samples: must be >= 10 (got 5)"),
    (["pivot", "--samples", "20001"], "--samples: must be <= 20000 (got 20001)"),
    (["tool", "--clear", "yes"], "unrecognized arguments: yes"),
    (["serve", "--pivot-max-rms-mm", "0"], "--pivot-max-rms-mm: must be >= 0.01 (got 0)"),
    (["sim", "pivot", "--tilt-deg", "0"], "--tilt-deg: must be > 0 (got 0)"),
    (["sim", "--tip-offset-mm", "0", "0", "2500"], "--tip-offset-mm: must be <= 2000 (got 2500)"),
]


@pytest.mark.parametrize(("argv", "words"), USAGE_CASES, ids=[" ".join(a) for a, _ in USAGE_CASES])
def test_user_errors_are_one_line_and_exit_2(
    argv: list[str], words: str, files: dict[str, str]
) -> None:
    args = [a.format(**files) for a in argv]
    if args[0] == "serve":
        args += ["--calibration-path", files["cal"]]
    code, stdout, stderr, _ = run(*args)
    assert code == 2, (code, stdout, stderr)
    assert stdout == ""
    assert_clean_error(stderr)
    assert words in stderr, stderr
    assert stderr.startswith("tracker-homing")


@pytest.fixture
def busy_port() -> Iterator[int]:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        yield listener.getsockname()[1]


def test_serve_on_a_taken_port_is_one_line_and_exit_2(busy_port: int, tmp_path: Path) -> None:
    code, _, stderr, _ = run(
        "serve", "--listen", tcp_endpoint(busy_port), "--calibration-path", str(tmp_path / "x")
    )
    assert code == 2
    assert_clean_error(stderr)
    assert f"--listen tcp/127.0.0.1:{busy_port}: cannot listen there" in stderr
    assert "choose another --listen" in stderr


UNREACHABLE: list[list[str]] = [
    ["teach"],
    ["zero"],
    ["verify", "--point", "1"],
    ["verify", "--expected", "0.1", "0", "0"],
    ["cancel"],
    ["reset"],
    ["load"],
    ["status"],
    ["calibration"],
    ["sim", "goto", "0.1", "0", "0"],
    ["sim", "base", "--translate-mm", "20", "0", "0"],
    ["watch"],
    ["mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0"],
    ["feed", "mocap", "--system", "mock", "--body", "tool=vive1"],
]


@pytest.mark.parametrize("argv", UNREACHABLE, ids=[" ".join(a) for a in UNREACHABLE])
def test_an_unreachable_endpoint_is_exit_3_within_the_timeout(argv: list[str]) -> None:
    endpoint = tcp_endpoint(free_port())  # nobody listens there
    timeout_s = 1.0
    cli = CliProcess("-v", *argv, "--connect", endpoint, "--timeout", str(timeout_s))
    cli.wait_stderr("opening a Zenoh session")
    opening = time.monotonic()
    code, _, stderr = cli.finish()
    took = time.monotonic() - opening
    print(f"{' '.join(argv)}: exit {code} {took:.2f} s after opening (timeout {timeout_s:g} s)")
    assert code == 3, (code, stderr)
    [line] = [x for x in stderr.splitlines() if x.startswith("tracker-homing:")]
    assert_clean_error(line)
    assert f"cannot reach Zenoh at {endpoint} within 1 s" in line
    assert "is `tracker-homing serve` running" in line and "client mode" in line
    # zenoh gives up at the timeout; OPEN_GRACE_S later the CLI would give up anyway.
    assert took < timeout_s + OPEN_GRACE_S + 1.0


def _serve_failure(*args: str) -> str:
    """Runs a serve that must fail to start: exit 2, its last stderr line in the one-line
    form, no traceback; returns that line."""
    code, stdout, stderr, _ = run("serve", *args)
    assert code == 2, (code, stdout, stderr)
    assert "Traceback" not in stderr, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("tracker-homing: "), stderr
    return last


@pytest.fixture
def udp_port() -> Iterator[int]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        yield taken.getsockname()[1]


def test_a_mavlink_in_port_taken_is_one_line_and_leaves_no_folder(
    udp_port: int, tmp_path: Path
) -> None:
    calibration = tmp_path / "new" / "cell" / "{id}.json"
    code, _, stderr, _ = run(
        "serve",
        "--listen",
        tcp_endpoint(free_port()),
        "--calibration-path",
        str(calibration),
        "--mavlink-in",
        f"udpin:127.0.0.1:{udp_port}",
    )
    assert code == 2, stderr
    assert_clean_error(stderr)
    assert f"tracker-homing: --mavlink-in: cannot listen on 'udpin:127.0.0.1:{udp_port}'" in stderr
    assert not (tmp_path / "new").exists()


def test_a_failed_start_leaves_no_folder_behind(tmp_path: Path) -> None:
    """The calibration folder is made at start to prove it writable; a start that fails
    afterwards (here: the tracker is already served) removes what it made."""
    with ServiceProcess(tmp_path / "first") as first:
        fresh = tmp_path / "fresh"
        line = _serve_failure(
            "--listen",
            tcp_endpoint(free_port()),
            "--connect",
            first.endpoint,
            "--calibration-path",
            str(fresh / "deeper" / "{id}.json"),
        )
    assert line.startswith("tracker-homing: cannot serve: tracker/vive1 is already served by")
    assert not fresh.exists()
    assert (tmp_path / "first").is_dir()  # the running one's folder is left alone


def test_serve_says_where_it_listens_and_in_which_mode(tmp_path: Path) -> None:
    port = free_port()
    with ServiceProcess(tmp_path, port=port) as service:
        line = service.wait_for_log("Zenoh peer session")
    assert f"listening on tcp/127.0.0.1:{port}, connecting to none" in line
