"""`serve --ros2` against a second ROS 2 implementation: `hiroz-peer`, on ZettaScale's hiroz 0.2.1.

hiroz (formerly ros-z) is ZettaScale's pure-Rust ROS 2 on Zenoh; it states that it speaks
rmw_zenoh_cpp's protocol. Every key expression, liveliness token, type hash, CDR body and
attachment that ``hiroz-peer`` uses is hiroz's own, so these tests hold the service against
an implementation written by the makers of Zenoh, next to ``ros2-peer`` (natnet_zenoh's ROS 2
layer, ``test_ros2_peer.py``). Everything goes through a real zenohd; expected values come
from the Zenoh side of the service and from the published type hashes.

Where hiroz and the service (or ``ros2-peer``) differ, the tests pin the difference and
``tests/interop/README.md`` says which side follows rmw_zenoh_cpp and why.

Run by ``make test-interop`` (not ``make test``).
"""

from __future__ import annotations

import functools
import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from support.ros2_peers import (
    PUBLISHED,
    TEACH,
    N,
    Peer,
    PoseFeed,
    assert_pose_equal,
    assert_taught_frame,
    at_position,
    homed_views,
    near_stamp,
    ros_cell,
    ros_stamp,
    stamp_of,
)
from support.service import ServiceProcess
from support.sessions import Collector, get_json, open_session

POSE_TOPIC = "/tracker_homing/vive1/pose"
TEACH_SERVICE = "/tracker_homing/vive1/teach"
ROSIDL_CALL = "call-rosidl"  # hiroz's client, the request with rosidl's placeholder byte


def test_hiroz_sees_pose_tf_and_tf_static_equal_to_the_homed_pose_and_the_taught_frame(
    tmp_path: Path, router: str, hiroz_peer: Path
) -> None:
    with ros_cell(tmp_path, router, hiroz_peer, "--pose-topic", POSE_TOPIC, "--tf") as cell:
        # hiroz's own RIHS01 hashes of the types are the published ones (they are in the keys)
        types = cell.peer.ready["types"]
        for name in ("PoseStamped_", "TFMessage_", "Trigger_"):
            (dds,) = [t for t in PUBLISHED if t.endswith(f"::{name}")]
            assert types[dds] == PUBLISHED[dds]
        views = homed_views(cell)
        # the service's attachment, decoded by hiroz: one publisher, numbered without a gap
        gids = {pose["attachment"]["source_gid"] for pose, _ in views}
        assert len(gids) == 1 and len(gids.pop()) == 32
        seqs = [e["attachment"]["sequence_number"] for e in cell.peer.of("pose")]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # none lost, in order

        calibration = get_json(cell.session, "tracker/vive1/calibration")[0][1]
        taught = [e for e in cell.peer.of("tf") if e["static"]]
        assert taught, "no /tf_static"
        assert_taught_frame(taught[-1], calibration)

        # a hiroz node that joins now still gets the taught frame (transient local)
        late = Peer(hiroz_peer, cell.router, "--tf", "--node-name", "late_joiner")
        try:
            event = late.wait(lambda e: e["event"] == "tf" and e["static"], 15.0, "/tf_static")
            assert_taught_frame(event, calibration)
        finally:
            late.close()


def test_hiroz_own_trigger_request_lacks_rosidl_s_placeholder_byte_and_is_refused(
    tmp_path: Path, router: str, hiroz_peer: Path
) -> None:
    with ros_cell(tmp_path, router, hiroz_peer) as cell:
        refused = cell.peer.call(TEACH_SERVICE, 10.0)
        # hiroz's TriggerRequest is the CDR header alone; the service's error reply (not a
        # Trigger request) is dropped by hiroz, whose call then ends without a response
        assert refused["request_cdr"] == "00010000"
        assert (refused["event"], refused["reason"]) == ("call_error", "no_response"), refused
        ok, status = get_json(cell.session, "tracker/vive1/status")[0]
        assert ok and status["last_result"] is None and status["last_error"] is None, status


def test_hiroz_trigger_calls_home_the_tracker_refuse_with_the_sentence_and_cancel(
    tmp_path: Path, router: str, hiroz_peer: Path
) -> None:
    call = functools.partial(Peer.call, verb=ROSIDL_CALL)
    with ros_cell(tmp_path, router, hiroz_peer, "--pose-topic", POSE_TOPIC) as cell:
        for point, position in enumerate(TEACH, 1):
            cell.goto(position)
            response = call(cell.peer, TEACH_SERVICE, 10.0)
            assert response["event"] == "response", response
            assert response["request_cdr"] == "0001000000"
            assert response["success"] is True and f"P{point} stored" in response["message"]
            ok, status = get_json(cell.session, "tracker/vive1/status")[0]
            assert ok and response["message"] == status["last_result"]["message"]
        assert "homing done" in response["message"]
        # the homing taught through hiroz: hiroz's poses equal the Zenoh homed poses
        mark = cell.peer.mark()
        seq = cell.goto((0.1, 0.2, 0.3))
        homed = cell.homed.wait_for_match(lambda r: r.json()["seq"] > seq, 10.0).json()
        assert homed["home_done"] is True
        assert math.dist([homed["position"][k] for k in "xyz"], (0.1, 0.2, 0.3)) < 0.01
        stamp = ros_stamp(homed["stamp"])
        pose = cell.peer.wait(
            lambda e: e["event"] == "pose" and near_stamp(stamp_of(e), stamp),
            10.0,
            "that homed pose",
            mark,
        )
        assert pose["frame_id"] == "cell"
        assert_pose_equal(pose["position"], pose["orientation"], homed)

        # a refused point: P2 where P1 was taught (closer than min_point_distance_m)
        assert call(cell.peer, TEACH_SERVICE, 10.0)["success"] is True  # P1 of a new homing
        refused = call(cell.peer, TEACH_SERVICE, 10.0)
        ok, status = get_json(cell.session, "tracker/vive1/status")[0]
        assert refused["event"] == "response" and refused["success"] is False, refused
        assert refused["message"] == status["last_error"]["message"]
        assert status["last_error"]["error"] == "too_close"

        # cancel: a teach that cannot end (the simulator stopped), cancelled by a call
        cell.sim.proc.send_signal(signal.SIGSTOP)
        try:
            cell.peer.send(f"{ROSIDL_CALL} {TEACH_SERVICE} 10")
            deadline = time.monotonic() + 10.0
            while get_json(cell.session, "tracker/vive1/status")[0][1]["pending"] is None:
                assert time.monotonic() < deadline, "the teach did not start"
                time.sleep(0.05)
            cancel = call(cell.peer, "/tracker_homing/vive1/cancel", 10.0)
            assert cancel["event"] == "response" and cancel["success"] is True, cancel
            ended = cell.peer.wait(
                lambda e: e["event"] == "response" and e["service"] == TEACH_SERVICE
                and "cancel" in e["message"],
                15.0,
                "the cancelled teach's answer",
            )  # fmt: skip
            assert ended["success"] is False
        finally:
            cell.sim.proc.send_signal(signal.SIGCONT)

        # a service that does not exist: hiroz's graph has no server, the call says so
        missing = call(cell.peer, "/tracker_homing/nobody/teach", 1.0)
        assert (missing["event"], missing["reason"]) == ("call_error", "not_available")


def test_a_pose_stamped_from_hiroz_feeds_and_homes_the_tracker(
    tmp_path: Path, router: str, hiroz_peer: Path
) -> None:
    topic = "/mocap/rigid_body_1/pose"
    serve = ["--mode", "client", "--connect", router, "--ros2", "--avg-samples", str(N)]
    serve += ["--ros2-input", f"{topic}=vive1"]
    r_bc = Rotation.from_euler("zyx", [-64.0, 9.0, 21.0], degrees=True)
    p_bc = np.array([-0.7, 1.1, 2.3])
    with (
        ServiceProcess(tmp_path, serve, listen=False) as service,
        open_session("client", connect=[router]) as session,
        Collector(session, "tracker/vive1/homed", capacity=10_000) as homed,
    ):
        service.wait_for_log(f"ROS 2: {topic} (geometry_msgs/msg/PoseStamped) feeds vive1")
        peer = Peer(hiroz_peer, router, "--publish-pose", topic)
        feed = PoseFeed(peer, r_bc, p_bc)
        try:
            [publisher] = peer.ready["publishers"]
            assert publisher["topic"] == topic
            for position in TEACH:
                feed.move_to(position)
                mark = homed.mark()  # a pose at the new place has reached the service
                there = functools.partial(at_position, position_c=position, r_bc=r_bc, p_bc=p_bc)
                homed.wait_for_match(there, 15.0, start=mark)
                response = peer.call(TEACH_SERVICE, 10.0, verb=ROSIDL_CALL)
                assert response["success"] is True, response
            assert "homing done" in response["message"]
            ok, calibration = get_json(session, "tracker/vive1/calibration")[0]
            assert ok and np.allclose(calibration["homing"]["r_bc"], r_bc.as_matrix(), atol=1e-9)
            p1 = calibration["homing"]["p1"]["position"]
            assert np.allclose([p1[k] for k in "xyz"], p_bc, atol=1e-9)
            feed.move_to((0.2, -0.1, 0.05))
            pose = homed.wait_for_match(
                lambda r: r.json()["frame"] == "homed"
                and math.dist([r.json()["position"][k] for k in "xyz"], (0.2, -0.1, 0.05)) < 1e-6,
                15.0,
            ).json()  # fmt: skip
            assert math.dist([pose["position"][k] for k in "xyz"], (0.2, -0.1, 0.05)) <= 1e-9
            expected_q = Rotation.identity()  # the body's axes are F_c's
            got_q = Rotation.from_quat([pose["orientation"][k] for k in "xyzw"])
            assert (got_q * expected_q.inv()).magnitude() <= 1e-9
            # seq is hiroz's publication sequence number, which counts from 0 (rmw_zenoh_cpp's
            # from 1): the pose published n-th (from 0) has seq n
            sec, nanosec = feed.stamps[pose["seq"]]
            assert pose["stamp"] == pytest.approx(sec + nanosec * 1e-9, abs=1e-6)
        finally:
            feed.stop()
            peer.close()
