"""`serve --ros2` through real Zenoh: what the service sends, decoded with rosbags.

Poses and transforms are compared with the Zenoh ``homed`` pose of the same sample (matched
by stamp); the taught frame with the calibration the service reports; Trigger calls are made
the way rmw_zenoh_cpp's client makes them (a get with the request's CDR and an attachment).
The independent check, a Rust ROS 2 node, is ``tests/interop/test_ros2_peer.py``.
"""

from __future__ import annotations

import collections
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest
import zenoh
import zenoh.ext
from scipy.spatial.transform import Rotation

from support.service import CLI, Cell, loads, served
from support.sessions import free_port, wait_until
from tracker_homing.wire import ros2_messages as ros

DOMAIN = 0
SERVE = ["--ros2", "--avg-samples", "20", "--ros2-domain", str(DOMAIN)]
NODE = ros.NodeName("tracker_homing")
REQUEST = b"\x00\x01\x00\x00\x00"  # std_srvs/srv/Trigger_Request: its one placeholder byte


def key(topic: str, type_name: str) -> str:
    return ros.data_key(DOMAIN, ros.Endpoint("MP", topic, type_name, ros.Qos()))


POSE_KEY = key("/tracker_homing/vive1/pose", ros.POSE_STAMPED)
TF_KEY = key("/tf", ros.TF_MESSAGE)
STATIC_KEY = key("/tf_static", ros.TF_MESSAGE)


class RosSamples:
    """Samples on a data key with their attachments (the callback only enqueues)."""

    def __init__(self, session: zenoh.Session, key: str, advanced: bool = False) -> None:
        self.items: collections.deque[tuple[bytes, bytes | None]] = collections.deque()
        self._cond = threading.Condition()
        self._sub: Any
        if advanced:  # rmw_zenoh's transient-local subscription
            self._sub = zenoh.ext.declare_advanced_subscriber(
                session,
                key,
                self._on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            )
        else:
            self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        attachment = None if sample.attachment is None else sample.attachment.to_bytes()
        with self._cond:
            self.items.append((sample.payload.to_bytes(), attachment))
            self._cond.notify_all()

    def wait_for(self, count: int, timeout_s: float = 15.0) -> list[tuple[bytes, bytes | None]]:
        with self._cond:
            if not self._cond.wait_for(lambda: len(self.items) >= count, timeout_s):
                raise AssertionError(f"{len(self.items)} of {count} samples in {timeout_s} s")
            return list(self.items)

    def close(self) -> None:
        self._sub.undeclare()


def decode(cdr: bytes, type_name: str) -> Any:
    return ros.TYPESTORE.deserialize_cdr(cdr, type_name)


def attachment_of(data: bytes | None) -> ros.Attachment:
    """The rmw_zenoh attachment a sample must carry."""
    assert data is not None, "a sample without an attachment"
    attachment = ros.decode_attachment(data)
    assert attachment is not None, data
    return attachment


def tokens(session: zenoh.Session, expr: str = "@ros2_lv/**") -> list[str]:
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get(expr, timeout=2.0) if r.ok)


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[Cell]:
    with served(tmp_path, SERVE) as cell:
        cell.service.wait_for_log("ROS 2 node /tracker_homing")
        yield cell


def test_without_ros2_nothing_of_ros2_is_declared(tmp_path: Path) -> None:
    with served(tmp_path, ["--avg-samples", "20"]) as cell:
        cell.homed_after(5, 0)
        assert tokens(cell.session) == []
        assert not any("ROS 2" in line for line in cell.service.lines)


def _by_stamp(samples: list[tuple[bytes, bytes | None]], type_name: str) -> dict[Any, Any]:
    """``{(sec, nanosec): (message, attachment)}`` of decoded samples."""
    found = {}
    for cdr, attachment in samples:
        message = decode(cdr, type_name)
        header = message.header if type_name == ros.POSE_STAMPED else message.transforms[0].header
        found[header.stamp.sec, header.stamp.nanosec] = (message, attachment)
    return found


def test_pose_and_tf_are_the_homed_pose(cell: Cell) -> None:
    cell.home()
    poses, transforms = RosSamples(cell.session, POSE_KEY), RosSamples(cell.session, TF_KEY)
    poses.wait_for(1)
    transforms.wait_for(1)
    homed = cell.homed_after(200, cell.sim.samples_sent)  # all sent once both subscribed
    last = ros.ros_time(homed[-1]["stamp"])
    deadline = time.monotonic() + 10.0
    while True:
        pose_by_stamp = _by_stamp(list(poses.items), ros.POSE_STAMPED)
        tf_by_stamp = _by_stamp(list(transforms.items), ros.TF_MESSAGE)
        if last in pose_by_stamp and last in tf_by_stamp:
            break
        assert time.monotonic() < deadline, "the last homed pose did not come on ROS 2"
        time.sleep(0.02)
    poses.close()
    transforms.close()
    publisher = "@ros2_lv/0/*/0/*/MP/%/%/tracker_homing"
    ((pose_token,), (tf_token,)) = (
        tokens(cell.session, f"{publisher}/%tracker_homing%vive1%pose/**"),
        tokens(cell.session, f"{publisher}/%tf/**"),
    )
    for doc in homed:
        message, pose_attachment = pose_by_stamp[ros.ros_time(doc["stamp"])]
        tf, tf_attachment = tf_by_stamp[ros.ros_time(doc["stamp"])]
        assert message.header.frame_id == "cell"
        p, q = message.pose.position, message.pose.orientation
        assert (p.x, p.y, p.z) == tuple(doc["position"][k] for k in "xyz")
        assert (q.x, q.y, q.z, q.w) == tuple(doc["orientation"][k] for k in "xyzw")
        (t,) = tf.transforms
        assert (t.header.frame_id, t.child_frame_id) == ("cell", "vive1")
        assert (t.transform.translation.x, t.transform.translation.y) == (p.x, p.y)
        assert (t.transform.translation.z, t.transform.rotation.w) == (p.z, q.w)
        assert attachment_of(pose_attachment).source_gid == ros.gid_of(pose_token)
        assert attachment_of(tf_attachment).source_gid == ros.gid_of(tf_token)
    seqs = [attachment_of(a).sequence_number for _, a in poses.items]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # consecutive: none lost


def test_raw_poses_are_in_the_base_frame(cell: Cell) -> None:
    poses = RosSamples(cell.session, POSE_KEY)
    (cdr, _), *_ = poses.wait_for(1)
    poses.close()
    assert decode(cdr, ros.POSE_STAMPED).header.frame_id == "tracker_base"


def static_frames(session: zenoh.Session, count: int = 1) -> list[Any]:
    """What a late-joining transient-local subscriber gets on /tf_static."""
    late = RosSamples(session, STATIC_KEY, advanced=True)
    try:
        return [decode(cdr, ros.TF_MESSAGE) for cdr, _ in late.wait_for(count)]
    finally:
        late.close()


def test_tf_static_is_the_taught_frame_for_late_joiners(cell: Cell) -> None:
    before = RosSamples(cell.session, STATIC_KEY, advanced=True)
    cell.home()
    (message,) = static_frames(cell.session)
    (t,) = message.transforms
    assert (t.header.frame_id, t.child_frame_id) == ("tracker_base", "cell")
    homing = cell.calibration()["homing"]
    r = t.transform.rotation
    rotation = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
    assert np.allclose(rotation, homing["r_bc"], atol=1e-12, rtol=0)
    origin = t.transform.translation
    assert (origin.x, origin.y, origin.z) == tuple(homing["p1"]["position"][k] for k in "xyz")
    (early,) = [decode(cdr, ros.TF_MESSAGE) for cdr, _ in before.wait_for(1)]
    before.close()
    assert early.transforms[0].transform == t.transform  # also sent to who was there already

    ok, _ = cell.command("reset")
    assert ok
    deadline = time.monotonic() + 10.0
    while (frames := static_frames(cell.session)[0].transforms) and time.monotonic() < deadline:
        time.sleep(0.05)  # the reset's republication may be a moment behind
    assert frames == []  # no stale frame for a late joiner after a reset


def call(
    session: zenoh.Session,
    service: str,
    payload: bytes | None,
    attachment: bytes | None,
    selector: str | None = None,
    target: zenoh.QueryTarget = zenoh.QueryTarget.ALL_COMPLETE,
) -> list[tuple[bool, bytes, bytes | None]]:
    """A Trigger call as rmw_zenoh_cpp's client makes it: (ok, payload, attachment) per reply."""
    key = selector or ros.data_key(DOMAIN, ros.Endpoint("SS", service, ros.TRIGGER, ros.Qos()))
    replies = []
    for reply in session.get(
        key,
        payload=payload,
        attachment=attachment,
        target=target,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=15.0,
    ):
        sample = reply.ok if reply.ok is not None else reply.err
        assert sample is not None
        extra = getattr(sample, "attachment", None)
        replies.append(
            (
                reply.ok is not None,
                sample.payload.to_bytes(),
                None if extra is None else extra.to_bytes(),
            )
        )
    return replies


def test_trigger_calls_teach_and_answer_with_the_clients_sequence_and_gid(cell: Cell) -> None:
    gid = bytes(range(16))
    for point, seq in ((1, 41), (2, 42)):
        cell.move([(0.0, 0.0, 0.0), (0.2, 0.0, 0.0)][point - 1])
        sent_ns = time.time_ns()
        ((ok, payload, attachment),) = call(
            cell.session,
            "/tracker_homing/vive1/teach",
            REQUEST,
            ros.encode_attachment(seq, sent_ns, gid),
        )
        assert ok
        response = decode(payload, "std_srvs/srv/Trigger_Response")
        assert response.success is True and f"P{point} stored" in response.message
        assert attachment is not None
        echoed = ros.decode_attachment(attachment)
        assert echoed is not None
        assert (echoed.sequence_number, echoed.source_gid) == (seq, gid)
        assert echoed.source_timestamp_ns >= sent_ns
    assert cell.status()["teach_point_order"] == 2
    # P3 on the P1-P2 line: refused, with the refusal's sentence
    cell.move((0.4, 0.0, 0.0))
    ((ok, payload, _),) = call(
        cell.session, "/tracker_homing/vive1/teach", REQUEST, ros.encode_attachment(43, 0, gid)
    )
    response = decode(payload, "std_srvs/srv/Trigger_Response")
    assert ok and response.success is False
    assert response.message == cell.status()["last_error"]["message"]


def test_a_pivot_trigger_runs_a_pivot(cell: Cell) -> None:
    """/tracker_homing/ID/pivot is cmd/pivot: a tracker held still is refused with the angle
    it needs, and the response carries that sentence."""
    ((ok, payload, _),) = call(
        cell.session,
        "/tracker_homing/vive1/pivot",
        REQUEST,
        ros.encode_attachment(7, 0, bytes(16)),
    )
    response = decode(payload, "std_srvs/srv/Trigger_Response")
    assert ok and response.success is False
    assert "at least 20 deg" in response.message
    last_error = cell.status()["last_error"]
    assert last_error["command"] == "pivot" and last_error["error"] == "too_little_rotation"


def test_the_fit_trigger_fits_the_points_taught_with_at(cell: Cell) -> None:
    gid, fit = bytes(range(16)), "/tracker_homing/vive1/fit"
    ((ok, payload, _),) = call(cell.session, fit, REQUEST, ros.encode_attachment(1, 0, gid))
    response = decode(payload, "std_srvs/srv/Trigger_Response")
    assert ok and response.success is False and "at least 3 points" in response.message
    for at in ((0.0, 0.0, 0.0), (0.3, 0.0, 0.0), (0.1, 0.2, 0.0)):
        cell.teach_at(at, params="at=" + ",".join(str(v) for v in at))
    ((ok, payload, _),) = call(cell.session, fit, REQUEST, ros.encode_attachment(2, 0, gid))
    response = decode(payload, "std_srvs/srv/Trigger_Response")
    assert ok and response.success is True and "frame fitted to 3 points" in response.message
    assert cell.status()["home_done"] is True
    assert cell.calibration()["homing"]["method"] == "fitted"


def test_calls_that_are_not_trigger_calls_run_nothing(cell: Cell) -> None:
    gid, teach = bytes(16), "/tracker_homing/vive1/teach"
    attachment = ros.encode_attachment(1, 0, gid)
    wildcard = "0/tracker_homing/*/teach/**"
    cases = {
        "no attachment": call(cell.session, teach, REQUEST, None),
        "bad attachment": call(cell.session, teach, REQUEST, b"\x01" * 33),
        "no payload": call(cell.session, teach, None, attachment),
        "not a request": call(cell.session, teach, REQUEST[:4] + b"\xff" * 100, attachment),
        # a complete queryable does not cover a wider key expression: it gets only a
        # best-matching query, which it refuses
        "key expression": call(
            cell.session, teach, REQUEST, attachment, wildcard, zenoh.QueryTarget.ALL
        ),
    }
    for what, replies in cases.items():
        assert len(replies) == 1 and replies[0][0] is False, (what, replies)
    status = cell.status()
    assert status["pending"] is None and status["teach_point_order"] == 0
    assert status["last_error"] is None


def test_tokens_go_when_the_service_stops(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        cell.service.wait_for_log("ROS 2 node /tracker_homing")
        declared = tokens(cell.session)
        kinds = collections.Counter(token.split("/")[5] for token in declared)
        assert kinds == {"NN": 1, "MP": 4, "SS": 10}, (
            declared
        )  # 10 Triggers, pivot and fit among them
        cell.service.stop()
        deadline = time.monotonic() + 10.0  # the Zenoh lease
        while tokens(cell.session) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert tokens(cell.session) == []


OPEN_WARNING = "ROS 2 without access control: any ROS 2 node in domain 0"


def test_ros2_without_access_control_warns_at_start(cell: Cell) -> None:
    # the test's cell has no credentials: no router could tell an operator from anyone
    [warning] = [line for line in cell.service.lines if OPEN_WARNING in line]
    assert " WARNING " in warning and "--ros2-read-only" in warning, warning


def test_ros2_read_only_publishes_and_offers_no_services(tmp_path: Path) -> None:
    with served(tmp_path, [*SERVE, "--ros2-read-only"]) as cell:
        line = cell.service.wait_for_log("ROS 2 node /tracker_homing")
        assert "no Trigger services (read-only)" in line, line
        assert not any(OPEN_WARNING in x for x in cell.service.lines)
        poses = RosSamples(cell.session, POSE_KEY)
        try:
            poses.wait_for(3)  # the topics are there
        finally:
            poses.close()
        kinds = collections.Counter(token.split("/")[5] for token in tokens(cell.session))
        assert kinds == {"NN": 1, "MP": 4}, kinds  # no service server token
        attachment = ros.encode_attachment(1, 0, bytes(16))
        for service in ("teach", "reset", "load", "pivot"):
            assert call(cell.session, f"/tracker_homing/vive1/{service}", REQUEST, attachment) == []
        status = cell.status()
        assert status["pending"] is None and status["last_result"] is None, status
        assert status["last_error"] is None, status


def test_ros2_read_only_needs_ros2() -> None:
    done = subprocess.run(
        [*CLI, "serve", "--ros2-read-only"], capture_output=True, text=True, timeout=60,
        check=False,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "ros2_read_only is a setting of the ROS 2 node: add ros2" in done.stderr


@pytest.mark.parametrize(
    ("args", "env", "error"),
    [
        (["--tracker", "vive-1"], {}, "tracker id 'vive-1' is part of ROS topic names"),
        (["--ros2-frame", "/cell"], {}, "invalid ROS frame id '/cell'"),
        (["--ros2-frame", "tracker_base"], {}, "must be three different frame ids"),
        ([], {"ROS_DOMAIN_ID": "abc"}, "ROS_DOMAIN_ID must be a whole number from 0 to 232"),
        (["--ros2-domain", "233"], {}, "--ros2-domain: must be <= 232 (got 233)"),
    ],
)
def test_invalid_ros2_settings_are_refused(
    args: list[str], env: dict[str, str], error: str
) -> None:
    done = subprocess.run(
        [*CLI, "serve", "--ros2", *args], capture_output=True, text=True, timeout=60,
        env={**os.environ, **env}, check=False,
    )  # fmt: skip
    assert done.returncode == 2 and error in done.stderr, done.stderr


def test_ros2_without_its_packages_is_one_clear_line(tmp_path: Path) -> None:
    hide = "import sys; sys.modules['rosbags'] = None; from tracker_homing.cli.main import main; "
    serve = ["serve", "--ros2", "--listen", f"tcp/127.0.0.1:{free_port()}"]
    serve += ["--calibration-path", str(tmp_path / "cal" / "{id}.json")]
    done = subprocess.run(
        [sys.executable, "-c", hide + "sys.exit(main(sys.argv[1:]))", *serve],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and "ros2 needs the Python packages rosbags" in lines[0], lines
    assert "pip install 'tracker-homing[ros2]'" in lines[0]
    assert lines[0].startswith("tracker-homing: ")
    assert not (tmp_path / "cal").exists()  # a start that fails leaves no folder behind


DIAGNOSTICS_KEY = key("/diagnostics", ros.DIAGNOSTIC_ARRAY)


def _diagnostics_of(samples: RosSamples, start: int) -> list[Any]:
    """vive1's DiagnosticStatus in each /diagnostics message from index ``start`` on."""
    found = []
    for cdr, _ in list(samples.items)[start:]:
        found += [s for s in decode(cdr, ros.DIAGNOSTIC_ARRAY).status if s.hardware_id == "vive1"]
    return found


def test_diagnostics_warn_while_poses_cannot_be_sent_on_ros2(cell: Cell) -> None:
    """A stamp of 3e9 s (the year 2065) is seconds, so Zenoh serves it, but it does not fit
    builtin_interfaces/Time (int32 seconds): /diagnostics turns WARN and says why, and OK
    again once the poses go out."""
    diagnostics = RosSamples(cell.session, DIAGNOSTICS_KEY)
    cell.sim.pause()
    payloads = [{k: v for k, v in loads(p).items() if k != "seq"} for p in cell.draw(400)]
    seen = len(diagnostics.wait_for(1))
    deadline = time.monotonic() + 15.0
    warned: list[Any] = []
    for i, doc in enumerate(payloads):
        cell.publish_raw([orjson.dumps({**doc, "stamp": 3e9 + i * 0.01})])
        warned = [s for s in _diagnostics_of(diagnostics, seen) if s.level == ros.WARN]
        if warned or time.monotonic() > deadline:
            break
        time.sleep(0.01)  # pacing the feed at about 100 Hz
    assert warned, "no WARN on /diagnostics while no pose could be sent"
    assert "poses not sent on ROS 2" in warned[0].message, warned[0].message
    assert "does not fit builtin_interfaces/Time" in warned[0].message, warned[0].message
    values = {kv.key: kv.value for kv in warned[0].values}
    assert int(values["poses_not_sent"]) >= 1
    cell.homed["vive1"].wait_for_match(  # Zenoh still serves the pose
        lambda item: item.json()["stamp"] >= 3e9, what="a homed pose stamped 3e9 s"
    )
    cell.sim.resume()
    seen = len(diagnostics.items)
    wait_until(
        lambda: any(s.level == ros.OK for s in _diagnostics_of(diagnostics, seen)) or None,
        15.0,
        0.05,
        "OK on /diagnostics once poses go out again",
    )
    diagnostics.close()
