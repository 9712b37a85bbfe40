"""`tracker-homing console`'s options: loopback by default, a warning otherwise, clear refusals."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from support.sessions import free_port
from tracker_homing.console.cli import is_loopback

from .cell import CLI

TIMEOUT_S = 60.0


def _console(*args: str, code: str | None = None) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-c", code, "console", *args] if code else [*CLI, "console", *args]
    return subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
        stdin=subprocess.DEVNULL,
    )


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.0.0.2", True),
        ("localhost", True),
        ("::1", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.1.10", False),
        ("cell-pc", False),
    ],
)
def test_which_hosts_are_loopback(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def test_a_host_elsewhere_warns_then_is_refused() -> None:
    # 192.0.2.1 (TEST-NET-1) is no address of this machine: nothing is bound, nothing is sent
    done = _console("--host", "192.0.2.1", "--port", str(free_port()))
    assert done.returncode == 2, done
    assert "anyone who learns the token can teach" in done.stderr
    assert "cannot serve the page on 192.0.2.1" in done.stderr and "Traceback" not in done.stderr
    assert done.stdout == ""


def test_a_taken_port_is_refused() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = _console("--port", str(port))
    assert done.returncode == 2, done
    assert f"cannot serve the page on 127.0.0.1:{port}" in done.stderr, done.stderr
    assert "warning" not in done.stderr.lower()


def test_bad_options_are_refused_in_one_line() -> None:
    for args, words in ((["--prefix", "a/*"], "invalid key prefix"), (["--port", "0"], "port")):
        done = _console(*args)
        assert done.returncode == 2 and words in done.stderr, done
        assert "Traceback" not in done.stderr


def test_without_viser_it_says_which_extra_to_install() -> None:
    code = (
        "import sys; sys.modules['viser'] = None; sys.argv[0] = 'tracker-homing'; "
        "from tracker_homing.cli.main import main; sys.exit(main(sys.argv[1:]))"
    )
    done = _console(code=code)
    assert done.returncode == 2, done
    assert "pip install 'tracker-homing[console]'" in done.stderr


def test_bad_authority_options_are_refused_in_one_line(tmp_path: Path) -> None:
    empty = tmp_path / "empty.token"
    empty.write_text("\n", "utf-8")
    cases = (
        (["--token", "short"], "16 to 256 characters"),
        (["--token", "a token with spaces in it"], "16 to 256 characters"),
        (["--token-file", str(tmp_path / "missing")], "cannot read the token file"),
        (["--token-file", str(empty)], "16 to 256 characters"),
        (["--allow-origin", "cell-pc"], "invalid --allow-origin"),
        (["--read-only", "--token", "a-token-of-16-chars"], "not allowed with"),
    )
    for args, words in cases:
        done = _console(*args, "--port", str(free_port()))
        assert done.returncode == 2 and words in done.stderr, (args, done)
        assert "Traceback" not in done.stderr and done.stdout == ""
