"""What the CLI and the library client make of replies: more than one answer is an error
(exit 3, every reply shown), ``unknown_tracker`` from a service that does not own the
tracker does not count, teach/zero/verify ask for a window that ends before the CLI gives up
and cancel it when they give up, verify's tolerance decides the exit code, and ``status``
is a summary on a terminal and JSON in a pipe.

The service side of ``cancel`` and ``verify`` is the lead's; here a test queryable that
answers as SPEC 5 says (``support.mimic``) stands in for it, and the tests marked "real
service" run against `tracker-homing serve` once it has those commands.
"""

from __future__ import annotations

import json
import os
import pty
import re
import select
import threading
import time
from pathlib import Path
from typing import Any

import orjson
import pytest
import zenoh

from support.cli import CliProcess, run
from support.mimic import MimicService, status_document
from support.service import ServiceProcess
from support.sessions import (
    RouterProcess,
    SessionFactory,
    free_port,
    get_json_when_ready,
    tcp_endpoint,
    zenoh_config,
)
from tracker_homing.cli.status_text import format_status
from tracker_homing.cli.streams import format_pose, read_pose
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import Status
from tracker_homing.contract.reading import read
from tracker_homing.io.client import (
    DEFAULT_AVERAGING_TIMEOUT_S,
    REPLY_MARGIN_S,
    AmbiguousReply,
    Reply,
    TrackerClient,
    UnreadableReply,
    choose_reply,
    window_timeout,
)


@pytest.fixture
def peer(zsession: SessionFactory) -> tuple[str, zenoh.Session]:
    endpoint = tcp_endpoint(free_port())
    return endpoint, zsession("peer", listen=[endpoint])


def _json(stdout: str) -> Any:
    return json.loads(stdout)


# ---------------------------------------------------------------------- choosing a reply
def _error(code: str) -> dict[str, Any]:
    """An error reply of teach with ``code``, as the contract has it."""
    return {"ok": False, "command": "teach", "error": code, "message": code, "tracker": "vive1"}


def test_choose_reply_counts_only_services_that_own_the_tracker() -> None:
    ok: Reply[Any] = Reply(True, {"ok": True}, "a")
    unknown: Reply[Any] = Reply(False, _error("unknown_tracker"), "b")
    busy: Reply[Any] = Reply(False, _error("busy"), "c")
    assert choose_reply([unknown, ok, unknown], "x") is ok
    assert choose_reply([unknown, busy], "x") is busy
    assert choose_reply([unknown], "x") is unknown  # nobody owns it: that is the answer
    with pytest.raises(AmbiguousReply) as caught:
        choose_reply([ok, unknown, busy], "teach of tracker/vive1")
    assert caught.value.replies == [ok, busy] and caught.value.exit_code == 3
    assert "from Zenoh ids a, c" in str(caught.value)


def test_the_window_asked_for_ends_before_the_cli_gives_up() -> None:
    default_window = HomingParams().avg_timeout_s
    assert default_window + REPLY_MARGIN_S == DEFAULT_AVERAGING_TIMEOUT_S
    assert window_timeout(DEFAULT_AVERAGING_TIMEOUT_S) == HomingParams().avg_timeout_s
    assert window_timeout(30.0) == 28.0
    assert window_timeout(2.0) == 1.5  # short timeouts keep three quarters
    assert window_timeout(0.01) == 0.1  # never below avg_timeout_s's bound
    assert window_timeout(1e6) == 3600.0


# ---------------------------------------------------------------------- two answers
def test_two_services_answering_is_exit_3_with_every_reply_shown(
    router: RouterProcess, zsession: SessionFactory, tmp_path: Path
) -> None:
    """A real service for vive1 and a second one (a test queryable answering like it)."""
    service = ServiceProcess(tmp_path, ["--mode", "client", "--connect", router.endpoint])
    service.listen = False
    with service, MimicService(zsession("client", connect=[router.endpoint])) as second:
        client = zsession("client", connect=[router.endpoint])
        get_json_when_ready(client, "tracker/vive1/status")
        for argv in (["status", "--json"], ["reset"]):
            code, stdout, stderr, _ = run(*argv, "--connect", router.endpoint)
            assert code == 3, (code, stdout, stderr)
            replies = _json(stdout)
            assert len(replies) == 2 and {r["ok"] for r in replies} == {True}
            assert {r["reply"]["tracker"] for r in replies} == {"vive1"}
            assert len({r["replier"] for r in replies}) == 2
            assert "2 replies to" in stderr and "stop all but one" in stderr
        assert len(second.received("reset")) == 1
        # The library client says the same.
        with pytest.raises(AmbiguousReply) as caught:
            TrackerClient(client, "vive1").status()
        assert len(caught.value.replies) == 2


def test_unknown_tracker_from_another_service_is_not_counted(
    router: RouterProcess, zsession: SessionFactory, tmp_path: Path
) -> None:
    """Two real services on one prefix, for different trackers: each answers the other's id
    with unknown_tracker, and the owner's reply is the one that counts."""
    common = ["--mode", "client", "--connect", router.endpoint]
    one = ServiceProcess(tmp_path / "a", ["--tracker", "vive1", *common])
    other = ServiceProcess(tmp_path / "b", ["--tracker", "other", *common])
    one.listen = other.listen = False
    with one, other:
        client = zsession("client", connect=[router.endpoint])
        get_json_when_ready(client, "tracker/vive1/status")
        get_json_when_ready(client, "tracker/other/status")
        code, stdout, stderr, _ = run("status", "--json", "--connect", router.endpoint)
        assert code == 0, stderr
        assert _json(stdout)["tracker"] == "vive1"
        code, stdout, _, _ = run("status", "--tracker", "nobody", "--connect", router.endpoint)
        assert code == 1 and _json(stdout)["error"] == "unknown_tracker"


# ---------------------------------------------------------------------- timeouts and cancel
def test_teach_asks_for_its_window_and_the_service_gives_up_first(
    peer: tuple[str, zenoh.Session],
) -> None:
    endpoint, session = peer
    with MimicService(session) as mimic:
        code, stdout, stderr, _ = run("teach", "--connect", endpoint, "--timeout", "2.4")
        teach = mimic.wait_for("teach")
    assert float(teach.parameters["timeout"]) == pytest.approx(1.8, abs=0.15)
    assert code == 1 and _json(stdout)["error"] == "timeout", (stdout, stderr)
    assert mimic.received("cancel") == []  # the service answered: nothing to cancel
    code, _, _, _ = run("teach", "--connect", tcp_endpoint(free_port()), "--timeout", "0.5")
    assert code == 3


def test_default_teach_timeout_covers_the_default_window(peer: tuple[str, zenoh.Session]) -> None:
    endpoint, session = peer
    with MimicService(session, hold=True) as mimic:
        cli = CliProcess("teach", "--connect", endpoint, "--samples", "20")
        try:
            teach = mimic.wait_for("teach")
        finally:
            cli.kill()
    assert teach.parameters["samples"] == "20"
    # The CLI's budget (12 s) less the time it took to connect, less the 2 s margin.
    window = float(teach.parameters["timeout"])
    assert HomingParams().avg_timeout_s - 1.0 < window <= HomingParams().avg_timeout_s


def test_on_its_own_timeout_the_cli_cancels_and_exits_3(peer: tuple[str, zenoh.Session]) -> None:
    endpoint, session = peer
    with MimicService(session, hold=True) as mimic:  # a service that never answers
        code, stdout, stderr, _ = run("zero", "--connect", endpoint, "--timeout", "1")
        assert code == 3 and stdout == "", stderr
        assert mimic.wait_for("cancel") is not None
    [line] = stderr.splitlines()
    # within what was left of the second after connecting
    assert re.match(r"tracker-homing: no reply to zero of tracker/vive1 within 0?\.?\d+ s", line)
    assert line.endswith("sent cancel: cancelled zero")


def test_cancel_and_verify_commands(peer: tuple[str, zenoh.Session]) -> None:
    endpoint, session = peer
    with MimicService(session, window_s=0.2) as mimic:
        code, stdout, _, _ = run("cancel", "--connect", endpoint)
        assert code == 0 and _json(stdout)["message"] == "nothing to cancel"
        code, stdout, stderr, _ = run("verify", "--point", "2", "--connect", endpoint)
        assert code == 0 and _json(stdout)["within_tolerance"] is True, stderr
        verify = mimic.wait_for("verify")
        assert verify.parameters["point"] == "2" and verify.payload is None
        code, _, _, _ = run("verify", "--expected", "0.5", "-0.1", "0", "--connect", endpoint)
        assert code == 0
        expected = mimic.wait_for("verify", count=2)
        assert "point" not in expected.parameters
        assert expected.payload == {"expected": {"x": 0.5, "y": -0.1, "z": 0.0}}
        mimic.within_tolerance = False
        code, stdout, stderr, _ = run("verify", "--point", "1", "--connect", endpoint)
        assert code == 1 and _json(stdout)["within_tolerance"] is False
        assert "outside the tolerance" in stderr


def test_library_client_cancels_a_held_teach_on_stop(peer: tuple[str, zenoh.Session]) -> None:
    endpoint, session = peer
    stop = threading.Event()

    def stop_once_held() -> None:
        mimic.wait_for("teach")
        stop.set()

    with (
        MimicService(session, hold=True) as mimic,
        zenoh.open(zenoh_config("client", connect=[endpoint])) as own,
    ):
        stopper = threading.Thread(target=stop_once_held)
        stopper.start()
        reply = TrackerClient(own, "vive1", stop=stop).teach(timeout_s=30.0)
        stopper.join(10)
    assert reply.interrupted and not reply.ok and reply.error == "cancelled"
    assert reply.cancel is not None and reply.cancel.ok
    assert len(mimic.received("cancel")) == 1


# ---------------------------------------------------------------------- status
def test_status_is_json_in_a_pipe_and_a_summary_on_a_terminal(
    peer: tuple[str, zenoh.Session],
) -> None:
    endpoint, session = peer
    doc = status_document("vive1")
    with MimicService(session, status=doc):
        code, stdout, _, _ = run("status", "--connect", endpoint)
        assert code == 0 and _json(stdout) == doc
        summary = _on_a_terminal("status", "--connect", endpoint)
        as_json = _on_a_terminal("status", "--json", "--connect", endpoint)
    assert json.loads(as_json) == doc
    lines = summary.splitlines()
    assert lines[0] == "vive1: frame raw, homed no, zeroed no"
    assert "P1 taught; teach P2 next: a point on the +X axis" in lines[1]
    assert "ok, last sample 4 ms ago, 12345 samples accepted, 2 rejected" in lines[2]
    assert "teach P2: 40 of 100 samples (40 %)" in lines[3]
    assert "last result: P1 stored; teach P2 next (at 2026-12-15T09:59:00+00:00)" in summary
    assert "last error:  P2 is 5.0 mm from P1" in summary
    assert len(lines) <= 8 and "{" not in summary


def test_the_summary_shouts_about_two_feeds() -> None:
    doc = status_document("vive1")
    assert "TWO FEEDS" not in format_status(Status.model_validate(doc))
    tracking = format_status(Status.model_validate({**doc, "duplicate_feed": True}))
    tracking = tracking.splitlines()[2]
    assert "TWO FEEDS on raw (duplicate_feed): stop one" in tracking


def test_a_renamed_field_fails_status_and_watch_loudly(peer: tuple[str, zenoh.Session]) -> None:
    """A service whose model renamed ``home_done`` (to ``homed``): ``status`` exits 3 with one
    line naming the field, not a summary or JSON with a blank; ``watch``'s line for such a pose
    fails the same way. A newer service's extra field is read (an older CLI, a newer service)."""
    endpoint, session = peer
    newer = {**status_document("vive1"), "a_field_of_tomorrow": 1}
    assert "homed no" in format_status(read(Status, newer, "the status"))
    renamed = status_document("vive1")
    renamed["homed"] = renamed.pop("home_done")
    with MimicService(session, status=renamed):
        code, stdout, stderr, _ = run("status", "--connect", endpoint)
    assert code == 3 and stdout == ""
    (line,) = stderr.splitlines()
    assert line.startswith("tracker-homing: the reply to status of tracker/vive1 does not match")
    assert "home_done: Field required" in line
    pose = {
        "tracker": "vive1", "seq": 1, "stamp": 0.0, "frame": "homed",
        "position": {"x": 0.1, "y": 0.2, "z": 0.3},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "rotmat": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "zyx_deg": [0.0, 0.0, 0.0],
        "homed": True, "zero_done": False, "teach_point_order": 3, "waiting_for_avg": False,
        "frame_valid": True,
    }  # fmt: skip
    with pytest.raises(UnreadableReply, match="home_done: Field required") as caught:
        format_pose(read_pose(orjson.dumps(pose)), 250.0)
    assert caught.value.exit_code == 3


def _on_a_terminal(*args: str) -> str:
    """A command's stdout when stdout is a terminal (a pty)."""
    master, slave = pty.openpty()
    try:
        cli = CliProcess(*args, stdout=slave)
        os.close(slave)
        chunks: list[bytes] = []
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # EIO: the child closed the terminal
                    break
                if not chunk:
                    break
                chunks.append(chunk)
            elif cli.proc.poll() is not None:
                break
        code, _, stderr = cli.finish(10.0)
        assert code == 0, stderr
        return b"".join(chunks).decode().replace("\r\n", "\n")
    finally:
        os.close(master)


# ---------------------------------------------------------------------- the real service
def _has_cancel(endpoint: str) -> bool:
    code, stdout, _, _ = run("cancel", "--connect", endpoint)
    return code == 0 or "unknown command" not in stdout


def test_real_service_cancels_a_held_teach_on_ctrl_c(tmp_path: Path) -> None:
    """Needs the service side of cancel (the lead's branch); skipped until it is merged."""
    with ServiceProcess(tmp_path) as service:
        if not _has_cancel(service.endpoint):
            pytest.skip("this service has no cmd/cancel yet (service side not merged)")
        cli = CliProcess("teach", "--connect", service.endpoint, "--timeout", "60")
        try:
            service.wait_for_log("teach P1 started")
            code, _ = cli.signal_and_time()
        finally:
            cli.kill()
        _, stdout, stderr = cli.finish()
        assert code == 1 and orjson.loads(stdout)["error"] == "cancelled", (stdout, stderr)
        _, status, _, _ = run("status", "--json", "--connect", service.endpoint)
        assert _json(status)["pending"] is None and _json(status)["teach_point_order"] == 0
