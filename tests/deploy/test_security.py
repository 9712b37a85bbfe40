"""The secure Zenoh configuration (deploy/zenoh/secure) enforced by a real router.

A router subprocess runs ``deploy/zenoh/secure/router.json5`` (only its listener and dictionary
path moved); client sessions play the service, operator, viewer and feed roles with the
credentials from the committed client configs. Every "must not arrive" check is followed by an
allowed message on the same key that must arrive, and the same scenario is run against a
control router (the same config with access control disabled) to show that the denied message
does arrive there, i.e. that the check could fail.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from support.deploy import (
    SECURE_DIR,
    WAIT_S,
    Inbox,
    client_config,
    get_replies,
    get_until_replied,
    open_role,
    router,
    secure_router_overrides,
)
from support.processes import LoggedProcess
from support.service import READY_LINE, ServiceProcess
from support.sessions import wait_until
from tracker_homing.wire import ros2_messages as ros

SECURE_ROUTER = SECURE_DIR / "router.json5"


@pytest.fixture(scope="module")
def secure_ep() -> Iterator[str]:
    """Endpoint of a router running the committed secure config."""
    with router(SECURE_ROUTER, secure_router_overrides()) as proc:
        yield proc.endpoint


@pytest.fixture(scope="module")
def control_ep() -> Iterator[str]:
    """Endpoint of the same router with access control disabled (authentication still on)."""
    overrides = {**secure_router_overrides(), "access_control/enabled": False}
    with router(SECURE_ROUTER, overrides) as proc:
        yield proc.endpoint


def test_client_without_credentials_cannot_connect(secure_ep: str) -> None:
    # No credentials: the handshake is refused and open() raises (connect.timeout_ms 0).
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(None, secure_ep))
    # A known user with a wrong password is refused the same way.
    wrong = {"transport/auth/usrpwd/password": "not-the-password"}
    with pytest.raises(zenoh.ZError):
        open_role("viewer", secure_ep, wrong)
    # An unknown user too.
    stranger = {"transport/auth/usrpwd/user": "mallory"}
    with pytest.raises(zenoh.ZError):
        open_role("viewer", secure_ep, stranger)
    # Positive control: the committed viewer credentials are accepted by the same router.
    with open_role("viewer", secure_ep) as viewer:
        assert viewer.info.routers_zid(), "the viewer session should see the router"


@dataclass
class CommandResult:
    """Replies each caller got, and the calls the service-role queryable saw."""

    operator_teach: list[tuple[bool, str]]
    viewer_teach: list[tuple[bool, str]]
    operator_zero: list[tuple[bool, str]]
    calls: list[str]


def _command_scenario(ep: str, tracker: str) -> CommandResult:
    """Service answers cmd/*; operator and viewer call teach; operator calls zero (error)."""
    calls: list[str] = []

    def on_query(query: zenoh.Query) -> None:
        try:
            name = str(query.key_expr).rsplit("/", 1)[-1]
            who = str(query.parameters)
            calls.append(f"{name}?{who}")
            if name == "zero":
                body = {"ok": False, "error": "busy", "message": "averaging in progress"}
                query.reply_err(json.dumps(body))
            else:
                query.reply(query.key_expr, json.dumps({"ok": True, "command": name}))
        except Exception as exc:
            query.reply_err(json.dumps({"ok": False, "error": "internal", "message": str(exc)}))

    base = f"tracker/{tracker}/cmd"
    with (
        open_role("service", ep) as service,
        open_role("operator", ep) as operator,
        open_role("viewer", ep) as viewer,
    ):
        queryable = service.declare_queryable("tracker/*/cmd/*", on_query)
        try:
            operator_first = get_until_replied(operator, f"{base}/teach?who=operator")
            viewer_replies = get_replies(viewer, f"{base}/teach?who=viewer")
            operator_zero = get_replies(operator, f"{base}/zero?who=operator")
        finally:
            queryable.undeclare()
    return CommandResult(operator_first, viewer_replies, operator_zero, calls)


def test_viewer_cannot_run_teach_operator_can(secure_ep: str) -> None:
    result = _command_scenario(secure_ep, "sec-cmd")
    assert result.operator_teach == [(True, json.dumps({"ok": True, "command": "teach"}))]
    # The viewer's query is dropped by the router: zero replies, the service never sees it.
    assert result.viewer_teach == []
    assert "teach?who=viewer" not in result.calls
    # Error replies (reply_err) reach the operator too.
    [(ok, payload)] = result.operator_zero
    assert not ok
    assert json.loads(payload)["error"] == "busy"
    assert result.calls == ["teach?who=operator", "zero?who=operator"]


def test_control_router_lets_viewer_run_teach(control_ep: str) -> None:
    result = _command_scenario(control_ep, "ctl-cmd")
    assert result.viewer_teach == [(True, json.dumps({"ok": True, "command": "teach"}))]
    assert "teach?who=viewer" in result.calls


def _raw_scenario(ep: str, tracker: str, intruder_role: str, acl_on: bool) -> list[str]:
    """The service subscribes to raw; ``intruder_role`` then the feed publish on it."""
    key = f"tracker/{tracker}/raw"
    inbox = Inbox()
    with (
        open_role("service", ep) as service,
        open_role("feed", ep) as feed,
        open_role(intruder_role, ep) as intruder,
    ):
        sub = service.declare_subscriber("tracker/*/raw", inbox.on_sample)
        feed_pub = feed.declare_publisher(key)
        intruder_pub = intruder.declare_publisher(key)
        try:
            assert wait_until(lambda: feed_pub.matching_status.matching), "feed never matched"
            if acl_on:
                # the router does not even tell the intruder that a subscriber exists
                assert not intruder_pub.matching_status.matching
            else:
                assert wait_until(lambda: intruder_pub.matching_status.matching)
            intruder_pub.put(f"from-{intruder_role}")
            # barrier on the intruder's own connection: an allowed round trip through the router
            assert get_until_replied(intruder, f"tracker/{tracker}/status") != []
            feed_pub.put("from-feed")
            assert inbox.wait_for("from-feed"), "positive control: the feed's sample must arrive"
            if not acl_on:
                assert inbox.wait_for(f"from-{intruder_role}")
        finally:
            intruder_pub.undeclare()
            feed_pub.undeclare()
            sub.undeclare()
    return inbox.snapshot()


@pytest.fixture()
def status_responder(request: pytest.FixtureRequest) -> Iterator[None]:
    """A service-role queryable on tracker/*/status, used as a round-trip barrier."""
    ep: str = request.getfixturevalue(request.param)
    with open_role("service", ep) as service:
        queryable = service.declare_queryable(
            "tracker/*/status", lambda q: q.reply(q.key_expr, '{"status": "ok"}')
        )
        try:
            yield
        finally:
            queryable.undeclare()


@pytest.mark.parametrize("status_responder", ["secure_ep"], indirect=True)
@pytest.mark.parametrize("intruder", ["viewer", "operator"])
def test_only_feeds_publish_raw(secure_ep: str, status_responder: None, intruder: str) -> None:
    received = _raw_scenario(secure_ep, f"sec-raw-{intruder}", intruder, acl_on=True)
    assert received == ["from-feed"]


@pytest.mark.parametrize("status_responder", ["control_ep"], indirect=True)
def test_control_router_lets_viewer_publish_raw(control_ep: str, status_responder: None) -> None:
    received = _raw_scenario(control_ep, "ctl-raw", "viewer", acl_on=False)
    assert sorted(received) == ["from-feed", "from-viewer"]


def _homed_scenario(ep: str, tracker: str, acl_on: bool) -> tuple[list[str], list[str]]:
    """A viewer subscribes to homed, a second viewer session only to tracker/**; a third viewer,
    then the service publish on homed. Returns (received on homed, received on tracker/**)."""
    key = f"tracker/{tracker}/homed"
    homed, everything = Inbox(), Inbox()
    with (
        open_role("service", ep) as service,
        open_role("viewer", ep) as viewer,
        open_role("viewer", ep) as wide_viewer,
        open_role("viewer", ep) as faker,
    ):
        sub = viewer.declare_subscriber("tracker/*/homed", homed.on_sample)
        wide = wide_viewer.declare_subscriber("tracker/**", everything.on_sample)
        service_pub = service.declare_publisher(key)
        faker_pub = faker.declare_publisher(key)
        try:
            assert wait_until(lambda: service_pub.matching_status.matching)
            if not acl_on:
                assert wait_until(lambda: faker_pub.matching_status.matching)
            faker_pub.put("fake-pose")
            service_pub.put("real-pose")
            assert homed.wait_for("real-pose"), "positive control: the service's pose must arrive"
            if not acl_on:
                assert homed.wait_for("fake-pose")
                assert everything.wait_for("real-pose")
        finally:
            faker_pub.undeclare()
            service_pub.undeclare()
            wide.undeclare()
            sub.undeclare()
    return homed.snapshot(), everything.snapshot()


def test_service_publishes_homed_viewer_receives_viewer_cannot_publish(secure_ep: str) -> None:
    homed, everything = _homed_scenario(secure_ep, "sec-homed", acl_on=True)
    assert homed == ["real-pose"]
    # A subscription on a key expression wider than the rules ("tracker/**") is refused
    # silently by the router: declare_subscriber succeeds locally but nothing is delivered
    # (unless another, allowed subscriber of the same session pulls the same samples in).
    assert everything == []


def test_control_router_lets_viewer_publish_homed(control_ep: str) -> None:
    homed, _ = _homed_scenario(control_ep, "ctl-homed", acl_on=False)
    assert sorted(homed) == ["fake-pose", "real-pose"]


def test_only_the_service_declares_alive(secure_ep: str) -> None:
    with (
        open_role("service", secure_ep) as service,
        open_role("viewer", secure_ep) as faker,
        open_role("operator", secure_ep) as operator,
    ):
        fake = faker.liveliness().declare_token("tracker/sec-fake/alive")
        real = service.liveliness().declare_token("tracker/sec-live/alive")
        try:
            alive: set[str] = set()

            def poll() -> bool:
                replies = operator.liveliness().get("tracker/*/alive", timeout=1.0)
                alive.update(str(r.ok.key_expr) for r in replies if r.ok is not None)
                return "tracker/sec-live/alive" in alive

            assert wait_until(poll), "positive control: the service's token must be visible"
            assert "tracker/sec-fake/alive" not in alive
        finally:
            real.undeclare()
            fake.undeclare()


def test_oversized_payload_is_dropped(secure_ep: str) -> None:
    key = "tracker/sec-size/status"
    inbox = Inbox()
    with (
        open_role("service", secure_ep) as service,
        open_role("viewer", secure_ep) as viewer,
    ):
        sub = viewer.declare_subscriber(key, inbox.on_sample)
        # BLOCK: the sender must not drop anything itself when its queue is full of fragments
        pub = service.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            assert wait_until(lambda: pub.matching_status.matching)
            pub.put("x" * 70_000)  # over the router's 64 KiB low_pass_filter
            pub.put("y" * 60_000)  # under it
            pub.put("small")
            assert inbox.wait_for("small")
            assert [len(item) for item in inbox.snapshot()] == [60_000, 5]
        finally:
            pub.undeclare()
            sub.undeclare()


def _make_test_certs(directory: Path) -> tuple[Path, Path, Path]:
    """A throwaway CA and a router certificate for localhost (openssl CLI). Returns
    (ca.crt, router.crt, router.key)."""
    ca_key, ca_crt = directory / "ca.key", directory / "ca.crt"
    key, csr, crt = directory / "router.key", directory / "router.csr", directory / "router.crt"
    ext = directory / "router.ext"
    ext.write_text(
        "subjectAltName=DNS:localhost,DNS:router,IP:127.0.0.1\n"
        "basicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\n"
        "extendedKeyUsage=serverAuth\n"
    )
    ca_subject = "/CN=tracker-homing test CA"
    ca_ext = ["-addext", "basicConstraints=critical,CA:TRUE"]
    ca_ext += ["-addext", "keyUsage=critical,keyCertSign,cRLSign"]
    commands = [
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", *ca_ext,
         "-keyout", str(ca_key), "-out", str(ca_crt), "-subj", ca_subject],
        ["openssl", "req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=router",
         "-keyout", str(key), "-out", str(csr)],
        ["openssl", "x509", "-req", "-in", str(csr), "-CA", str(ca_crt), "-CAkey", str(ca_key),
         "-CAcreateserial", "-days", "2", "-out", str(crt), "-extfile", str(ext)],
    ]  # fmt: skip
    for command in commands:
        subprocess.run(command, check=True, capture_output=True, timeout=30)
    return ca_crt, crt, key


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl CLI not installed")
def test_tls_listener_with_generated_certs(tmp_path: Path) -> None:
    ca_crt, crt, key = _make_test_certs(tmp_path)
    overrides = {
        **secure_router_overrides(),
        "transport/link/tls": {"listen_certificate": str(crt), "listen_private_key": str(key)},
    }
    with router(SECURE_ROUTER, overrides, scheme="tls") as proc:
        endpoint = proc.endpoint.replace("127.0.0.1", "localhost")
        trust = {"transport/link/tls/root_ca_certificate": str(ca_crt)}
        # Without our CA the router's certificate is not trusted: open fails.
        with pytest.raises(zenoh.ZError):
            open_role("viewer", endpoint)
        inbox = Inbox()
        with (
            open_role("service", endpoint, trust) as service,
            open_role("viewer", endpoint, trust) as viewer,
        ):
            sub = viewer.declare_subscriber("tracker/*/homed", inbox.on_sample)
            pub = service.declare_publisher("tracker/tls/homed")
            try:
                assert wait_until(lambda: pub.matching_status.matching)
                pub.put("pose-over-tls")
                assert inbox.wait_for("pose-over-tls", timeout=WAIT_S)
            finally:
                pub.undeclare()
                sub.undeclare()


# --- one service per tracker under the secure ACL ------------------------------------------

CHECK_RULES = {  # the service role's rules for its start-up checks, by what they let it see
    "alive token": ("service_check_alive", "service_check_alive_answers"),
    "status reply": ("service_check_status", "service_check_status_answers"),
}


def _secure_service(folder: Path, endpoint: str, *args: str) -> ServiceProcess:
    """`serve` for vive1 with the committed secure service config, on ``endpoint``."""
    folder.mkdir(exist_ok=True)
    config = ["--zenoh-config", str(SECURE_DIR / "service.json5"), "--connect", endpoint]
    return ServiceProcess(folder, [*config, *args], listen=False)


def test_a_second_service_under_the_secure_acl_exits_2(secure_ep: str, tmp_path: Path) -> None:
    # Another folder for the second one: what stops it must be the Zenoh check, as on a
    # second host, not the calibration file's lock.
    with _secure_service(tmp_path / "first", secure_ep) as first:
        second = _secure_service(tmp_path / "second", secure_ep)
        with _stopped_after(second.launch()) as process:
            code = process.wait_exit(20.0)
            assert code == 2, process.log()
        line = second.wait_for_log("cannot serve")
        assert f"is already served by Zenoh id {_zid_of(first)}" in line, line
        assert first.proc is not None and first.proc.poll() is None  # the first one serves on


def test_the_service_role_runs_no_command(secure_ep: str, tmp_path: Path) -> None:
    """The service's credentials serve commands; they cannot send one (get or put)."""
    with (
        _secure_service(tmp_path, secure_ep),
        open_role("service", secure_ep) as intruder,
        open_role("operator", secure_ep) as operator,
    ):
        _status(operator)  # the service answers
        assert get_replies(intruder, "tracker/vive1/cmd/reset") == []
        intruder.put("tracker/vive1/cmd/reset", b"")
        # barrier on the intruder's own link: the service answers its status query after
        # it would have run the put
        status = _status(intruder)
        assert status["puts"]["executed"] == 0 and status["last_result"] is None, status
        # positive control: the operator's put runs
        operator.put("tracker/vive1/cmd/reset", b"")
        assert wait_until(lambda: _status(operator)["puts"]["executed"] == 1), "operator's put"
        assert _status(operator)["last_result"]["command"] == "reset"


def test_a_viewer_may_export_but_not_teach(secure_ep: str, tmp_path: Path) -> None:
    """Export reads the frame (contract §11): a viewer's get on cmd/export reaches the service."""
    with _secure_service(tmp_path, secure_ep), open_role("viewer", secure_ep) as viewer:
        _status(viewer)  # the service answers
        [(ok, payload)] = get_until_replied(viewer, "tracker/vive1/cmd/export?format=json")
        assert not ok and json.loads(payload)["error"] == "not_homed", payload
        assert get_replies(viewer, "tracker/vive1/cmd/teach") == []


def test_a_viewer_may_read_the_tool_but_not_pivot_or_clear_it(
    secure_ep: str, tmp_path: Path
) -> None:
    """cmd/tool (get) is a read (contract §11); pivot and clearing the tool (a put) are changes."""
    with (
        _secure_service(tmp_path, secure_ep),
        open_role("viewer", secure_ep) as viewer,
        open_role("operator", secure_ep) as operator,
    ):
        _status(viewer)  # the service answers
        [(ok, payload)] = get_until_replied(viewer, "tracker/vive1/cmd/tool")
        assert ok and json.loads(payload)["tool"] is None, payload
        assert get_replies(viewer, "tracker/vive1/cmd/pivot") == []
        viewer.put("tracker/vive1/cmd/tool", b'{"clear": true}')
        status = _status(viewer)  # barrier: answered after the service would have run the put
        assert status["puts"] == {"executed": 0, "falling_edge": 0, "invalid": 0, "not_put": 0}
        # positive control: the operator's put clears (there is no tool: an ok no-op)
        operator.put("tracker/vive1/cmd/tool", b'{"clear": true}')
        assert wait_until(lambda: _status(operator)["puts"]["executed"] == 1), "operator's put"
        result = _status(operator)["last_result"]
        assert result["command"] == "tool" and result["cleared"] is False, result


def test_a_viewer_may_list_the_history_but_not_fit_or_roll_back(
    secure_ep: str, tmp_path: Path
) -> None:
    """History is a read (contract §11); fit, teach?at and load?revision are changes."""
    with (
        _secure_service(tmp_path, secure_ep),
        open_role("viewer", secure_ep) as viewer,
        open_role("operator", secure_ep) as operator,
    ):
        _status(viewer)  # the service answers
        [(ok, payload)] = get_until_replied(viewer, "tracker/vive1/cmd/history")
        assert ok and json.loads(payload)["entries"] == [], payload
        for change in ("fit", "load?revision=1", "teach?at=0,0,0"):
            assert get_replies(viewer, f"tracker/vive1/cmd/{change}") == [], change
        viewer.put("tracker/vive1/cmd/fit", b"")
        assert _status(viewer)["puts"]["executed"] == 0
        # positive control: the operator's fit reaches the service (and is refused there)
        [(ok, payload)] = get_until_replied(operator, "tracker/vive1/cmd/fit")
        assert not ok and json.loads(payload)["error"] == "too_few_points", payload


@contextmanager
def _stopped_after(process: LoggedProcess) -> Iterator[LoggedProcess]:
    """``process``, stopped when the block ends while it still runs (a failed test)."""
    try:
        yield process
    finally:
        if process.proc.poll() is None:
            process.stop()


def _zid_of(service: ServiceProcess) -> str:
    line = service.wait_for_log(READY_LINE)
    return line.rsplit("(Zenoh id ", 1)[1].rstrip(")")


@pytest.mark.parametrize("denied", sorted(CHECK_RULES))
def test_a_denied_uniqueness_check_stops_the_service(denied: str, tmp_path: Path) -> None:
    """A denied query comes back empty, like an unanswered one: the service must notice."""
    policies = json.loads(
        zenoh.Config.from_file(str(SECURE_ROUTER)).get_json("access_control/policies")
    )
    for policy in policies:
        policy["rules"] = [r for r in policy["rules"] if r not in CHECK_RULES[denied]]
    overrides = {**secure_router_overrides(), "access_control/policies": policies}
    with router(SECURE_ROUTER, overrides) as proc:
        service = _secure_service(tmp_path, proc.endpoint)
        with _stopped_after(service.launch()) as process:
            code = process.wait_exit(20.0)
            assert code == 2, process.log()
        line = service.wait_for_log("cannot serve")
        assert "the check that no other service serves it is denied" in line, line
        assert f"does not see its own {denied}" in line, line


# --- ROS 2 under the same roles ------------------------------------------------------------

TRIGGER_REQUEST = b"\x00\x01\x00\x00\x00"  # std_srvs/srv/Trigger_Request: one placeholder byte
RAW = json.dumps(
    {
        "position": {"x": 0.1, "y": 0.2, "z": 0.3},
        "orientation": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0},
    }
)


def _trigger(session: zenoh.Session, service: str) -> list[tuple[bool, bytes]]:
    """A Trigger call as rmw_zenoh_cpp's client makes it: (ok, payload) per reply."""
    key = ros.data_key(
        0, ros.Endpoint("SS", f"/tracker_homing/vive1/{service}", ros.TRIGGER, ros.Qos())
    )
    replies = session.get(
        key,
        payload=TRIGGER_REQUEST,
        attachment=ros.encode_attachment(1, 0, bytes(16)),
        target=zenoh.QueryTarget.ALL_COMPLETE,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=WAIT_S,
    )
    out = []
    for reply in replies:
        sample = reply.ok if reply.ok is not None else reply.err
        assert sample is not None
        out.append((reply.ok is not None, sample.payload.to_bytes()))
    return out


def _status(session: zenoh.Session) -> dict[str, Any]:
    [(ok, payload)] = get_until_replied(session, "tracker/vive1/status")
    assert ok, payload
    doc = json.loads(payload)
    assert isinstance(doc, dict)
    return doc


def test_ros2_operators_call_triggers_viewers_read_topics(secure_ep: str, tmp_path: Path) -> None:
    service = _secure_service(tmp_path, secure_ep, "--ros2", "--ros2-domain", "0")
    pose_key = ros.data_key(
        0, ros.Endpoint("MP", "/tracker_homing/vive1/pose", ros.POSE_STAMPED, ros.Qos())
    )
    poses = Inbox()
    with (
        service,
        open_role("operator", secure_ep) as operator,
        open_role("viewer", secure_ep) as viewer,
        open_role("feed", secure_ep) as feed,
    ):
        line = service.wait_for_log("ROS 2 node /tracker_homing")
        assert "10 Trigger services" in line, line
        assert not any("ROS 2 without access control" in x for x in service.lines)
        sub = viewer.declare_subscriber(pose_key, lambda s: poses.add("pose"))
        try:
            # a viewer receives the ROS 2 poses of the raw samples a feed sends
            assert wait_until(
                lambda: feed.put("tracker/vive1/raw", RAW) or poses.wait_for("pose", 0.05)
            ), "the viewer got no ROS 2 pose"
            # an operator's call runs (retried: the service's declarations take a moment)
            assert wait_until(lambda: _trigger(operator, "reset") != []), "no reply to reset"
            assert _status(viewer)["last_result"]["command"] == "reset"
            # a viewer's call is dropped by the router: no reply, nothing runs
            assert _trigger(viewer, "load") == []
            assert _trigger(viewer, "pivot") == []
            assert _trigger(viewer, "fit") == []
            status = _status(viewer)
            assert status["last_error"] is None and status["pending"] is None, status
            # positive control: the same call from an operator runs (and fails: no file yet)
            [(ok, payload)] = _trigger(operator, "load")
            response: Any = ros.TYPESTORE.deserialize_cdr(payload, "std_srvs/srv/Trigger_Response")
            assert ok and response.success is False
            assert _status(viewer)["last_error"]["command"] == "load"
        finally:
            sub.undeclare()
