"""The pure ROS 2 layer (rmw_zenoh_cpp's protocol) against independent expectations.

Type hashes are compared with the values rmw_zenoh_cpp peers publish on Jazzy (the
``natnet_zenoh`` crate's tests, checked against ROS 2 nodes); CDR is decoded with rosbags and
compared with the values that went in; tokens are parsed by a parser written here from
rmw_zenoh's design document and compared field by field; GIDs use XXH3-128's published test
vector.
"""

from __future__ import annotations

import math
import struct
from datetime import datetime, timezone
from fractions import Fraction
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.calibration import make_homing
from support.ros2_cdr import pose_stamped_cdr
from tracker_homing.contract.calibration import CalibrationState
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import ReferenceStatus, ServiceInfo, Status, VerifyResult
from tracker_homing.core.commands import Request
from tracker_homing.core.homing import OutputPose, TrackerHoming, VerifyTarget, failure
from tracker_homing.core.samples import Sample
from tracker_homing.core.tracker import TrackerCore
from tracker_homing.wire import ros2_messages as ros

# Published RIHS01 hashes (ROS 2 Jazzy; also Kilted: these types did not change).
PUBLISHED = {
    "geometry_msgs/msg/PoseStamped": (
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    ),
    "tf2_msgs/msg/TFMessage": (
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
    ),
    "diagnostic_msgs/msg/DiagnosticArray": (
        "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e"
    ),
    "std_srvs/srv/Trigger": (
        "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f"
    ),
    "std_srvs/srv/Trigger_Request": (
        "RIHS01_d010825374ce8918e72bfd826c82603e60f45419e932ea976f807b74a863a199"
    ),
    "std_srvs/srv/Trigger_Response": (
        "RIHS01_2d946c21e2fc3f1e9ca6986a8191d85fcc70097a8bb7771a053564bc47009cdf"
    ),
    "std_srvs/srv/Trigger_Event": (
        "RIHS01_ec4a1d26b0575e61906890342aba9523a2360e9845857c5590fa6e23bc39e1c2"
    ),
    "service_msgs/msg/ServiceEventInfo": (
        "RIHS01_41bcbbe07a75c9b52bc96bfd5c24d7f0fc0a08c0cb7921b3373c5732345a6f45"
    ),
}
ZID = "228209bc26dc6c3bc2bdb3b8c30512f4"


@pytest.mark.parametrize("type_name", sorted(PUBLISHED))
def test_type_hashes_equal_the_published_ones(type_name: str) -> None:
    assert ros.type_hash(type_name) == PUBLISHED[type_name]


def test_dds_type_names() -> None:
    assert ros.dds_type_name("geometry_msgs/msg/PoseStamped") == (
        "geometry_msgs::msg::dds_::PoseStamped_"
    )
    assert ros.dds_type_name("std_srvs/srv/Trigger") == "std_srvs::srv::dds_::Trigger_"


# --- QoS, keys, tokens, GIDs ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("qos", "text"),
    [
        (ros.Qos(depth=10), "::,10:,:,:,,"),  # rclcpp QoS(10)
        (ros.Qos(depth=1, transient_local=True), ":1:,1:,:,:,,"),  # tf2 static
        (ros.Qos(depth=5, reliable=False), "2::,5:,:,:,,"),  # sensor data
        (ros.Qos(depth=42), "::,:,:,:,,"),  # rmw_zenoh's defaults: every field empty
    ],
)
def test_qos_text(qos: ros.Qos, text: str) -> None:
    assert qos.text() == text


POSE = ros.Endpoint("MP", "/tracker_homing/vive1/pose", ros.POSE_STAMPED, ros.Qos(depth=10))
NODE = ros.NodeName("tracker_homing")


def test_data_keys() -> None:
    assert ros.data_key(0, POSE) == (
        "0/tracker_homing/vive1/pose/geometry_msgs::msg::dds_::PoseStamped_/"
        + PUBLISHED[ros.POSE_STAMPED]
    )
    teach = ros.Endpoint("SS", "/tracker_homing/vive1/teach", ros.TRIGGER, ros.Qos())
    assert ros.data_key(7, teach) == (
        "7/tracker_homing/vive1/teach/std_srvs::srv::dds_::Trigger_/" + PUBLISHED[ros.TRIGGER]
    )


def test_node_token() -> None:
    assert ros.node_token(0, ZID, NODE) == f"@ros2_lv/0/{ZID}/0/0/NN/%/%/tracker_homing"
    other = ros.NodeName("cam", namespace="/cell/a", enclave="/secure")
    assert ros.node_token(3, ZID, other) == f"@ros2_lv/3/{ZID}/0/0/NN/%secure/%cell%a/cam"


def parse_token(token: str) -> dict[str, Any]:
    """rmw_zenoh's token layout (its design.md), read here independently of the code."""
    parts = token.split("/")
    assert parts[0] == "@ros2_lv"
    names = ["domain", "zid", "node_id", "entity_id", "kind", "enclave", "namespace", "node"]
    fields: dict[str, Any] = dict(zip(names, parts[1:9], strict=True))
    if fields["kind"] != "NN":
        assert len(parts) == 13, token
        fields.update(zip(["name", "type", "hash", "qos"], parts[9:], strict=True))
    for name in ("enclave", "namespace", "node", "name"):
        if name in fields:
            fields[name] = fields[name].replace("%", "/")
    return fields


def test_publisher_token_field_by_field() -> None:
    token = ros.endpoint_token(0, ZID, NODE, 1, POSE)
    assert token == (
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%/tracker_homing/%tracker_homing%vive1%pose/"
        f"geometry_msgs::msg::dds_::PoseStamped_/{PUBLISHED[ros.POSE_STAMPED]}/::,10:,:,:,,"
    )
    assert parse_token(token) == {
        "domain": "0",
        "zid": ZID,
        "node_id": "0",
        "entity_id": "1",
        "kind": "MP",
        "enclave": "/",
        "namespace": "/",
        "node": "tracker_homing",
        "name": "/tracker_homing/vive1/pose",
        "type": "geometry_msgs::msg::dds_::PoseStamped_",
        "hash": PUBLISHED[ros.POSE_STAMPED],
        "qos": "::,10:,:,:,,",
    }


def test_service_token_field_by_field() -> None:
    teach = ros.Endpoint("SS", "/tracker_homing/vive1/teach", ros.TRIGGER, ros.Qos(depth=10))
    fields = parse_token(ros.endpoint_token(12, ZID, NODE, 9, teach))
    assert (fields["domain"], fields["entity_id"], fields["kind"]) == ("12", "9", "SS")
    assert fields["name"] == "/tracker_homing/vive1/teach"
    assert (fields["type"], fields["hash"]) == (
        "std_srvs::srv::dds_::Trigger_",
        PUBLISHED[ros.TRIGGER],
    )


def test_gid_is_xxh3_128_little_endian() -> None:
    # XXH3-128 of the empty input is 99aa06d3014798d86001c324468d497f (canonical, high first)
    assert ros.gid_of("") == bytes.fromhex("99aa06d3014798d86001c324468d497f")[::-1]
    token = ros.node_token(0, ZID, NODE)
    assert ros.gid_of(token) != ros.gid_of(token + "x")
    assert len(ros.gid_of(token)) == 16


def test_attachment_layout_and_round_trip() -> None:
    gid = bytes(range(16))
    data = ros.encode_attachment(7, 1_765_700_000_123_456_789, gid)
    assert len(data) == 33
    assert struct.unpack("<q", data[0:8]) == (7,)
    assert struct.unpack("<q", data[8:16]) == (1_765_700_000_123_456_789,)
    assert data[16] == 16 and data[17:] == gid
    assert ros.decode_attachment(data) == ros.Attachment(7, 1_765_700_000_123_456_789, gid)
    assert ros.decode_attachment(data[:-1]) is None
    assert ros.decode_attachment(data + b"\x00") is None
    assert ros.decode_attachment(data[:16] + b"\x0f" + data[17:]) is None


# --- stamps ---------------------------------------------------------------------------------


@given(st.floats(min_value=-2.0e9, max_value=2.1e9, allow_nan=False))
def test_ros_time_is_the_nearest_nanosecond(stamp: float) -> None:
    sec, nanosec = ros.ros_time(stamp)
    assert 0 <= nanosec < 1_000_000_000
    error = Fraction(sec * 1_000_000_000 + nanosec) - Fraction(stamp) * 1_000_000_000
    assert abs(error) <= Fraction(1, 2) + Fraction(1, 10**6)


def test_ros_time_refuses_what_time_cannot_hold() -> None:
    assert ros.ros_time(0.9999999999) == (1, 0)
    assert ros.ros_time(-0.5) == (-1, 500_000_000)
    for stamp in (2.0**31, -(2.0**31) - 1.0, 1e300):
        with pytest.raises(ValueError, match="builtin_interfaces/Time"):
            ros.ros_time(stamp)


# --- pose messages --------------------------------------------------------------------------

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
frames = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_/.-0123456789", min_size=1, max_size=40)


def output_pose(
    position: tuple[float, float, float], wxyz: tuple[float, ...], stamp: float
) -> OutputPose:
    w, x, y, z = wxyz
    return OutputPose(
        1, stamp, "homed", position, (w, x, y, z), ((1.0, 0.0, 0.0),) * 3, (0.0, 0.0, 0.0),
        True, False, 3, False, True,
    )  # fmt: skip


poses = st.builds(
    output_pose,
    st.tuples(finite, finite, finite),
    st.tuples(finite, finite, finite, finite),
    st.floats(min_value=0.0, max_value=2.1e9, allow_nan=False),
)


@settings(max_examples=300)
@given(poses, frames, frames, st.sampled_from(["vive1", "t0", "a" * 64]), st.booleans())
def test_fast_pose_cdr_is_rosbags_byte_for_byte(
    pose: OutputPose, frame: str, base: str, tracker: str, homed: bool
) -> None:
    pose_cdr, tf_cdr = ros.PoseCdr(tracker, frame, base).encode(pose, homed)
    frame_id = frame if homed else base
    assert pose_cdr == ros.serialize(ros.pose_stamped(pose, frame_id), ros.POSE_STAMPED)
    assert tf_cdr == ros.serialize(ros.pose_transform(pose, frame_id, tracker), ros.TF_MESSAGE)


def test_pose_stamped_bytes_as_the_cdr_spec_lays_them_out() -> None:
    pose = output_pose((1.0, 2.0, 3.0), (0.5, -0.5, 0.25, 0.75), 12.5)
    pose_cdr, _ = ros.PoseCdr("vive1", "cell", "tracker_base").encode(pose, True)
    expected = (
        b"\x00\x01\x00\x00"  # encapsulation: CDR little endian
        + struct.pack("<iI", 12, 500_000_000)  # stamp
        + struct.pack("<I", 5) + b"cell\x00"  # frame_id, length with its NUL: body offset 17
        + b"\x00" * 7  # float64 align to 8 from the body's start: offset 24
        + struct.pack("<7d", 1.0, 2.0, 3.0, -0.5, 0.25, 0.75, 0.5)  # x y z, then x y z w
    )  # fmt: skip
    assert pose_cdr == expected


@given(poses, st.booleans())
def test_pose_cdr_decodes_to_the_pose(pose: OutputPose, homed: bool) -> None:
    pose_cdr, tf_cdr = ros.PoseCdr("vive1", "cell", "tracker_base").encode(pose, homed)
    frame_id = "cell" if homed else "tracker_base"
    w, x, y, z = pose.orientation
    sec, nanosec = ros.ros_time(pose.stamp)
    message: Any = ros.TYPESTORE.deserialize_cdr(pose_cdr, ros.POSE_STAMPED)
    assert message.header.frame_id == frame_id
    assert (message.header.stamp.sec, message.header.stamp.nanosec) == (sec, nanosec)
    p, q = message.pose.position, message.pose.orientation
    assert (p.x, p.y, p.z) == pose.position and (q.x, q.y, q.z, q.w) == (x, y, z, w)
    tf: Any = ros.TYPESTORE.deserialize_cdr(tf_cdr, ros.TF_MESSAGE)
    (transform,) = tf.transforms
    assert (transform.header.frame_id, transform.child_frame_id) == (frame_id, "vive1")
    t, r = transform.transform.translation, transform.transform.rotation
    assert (t.x, t.y, t.z) == pose.position and (r.x, r.y, r.z, r.w) == (x, y, z, w)


def test_a_stamp_outside_time_is_refused_not_wrapped() -> None:
    pose = output_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 3e9)
    with pytest.raises(ValueError, match="builtin_interfaces/Time"):
        ros.PoseCdr("vive1", "cell", "tracker_base").encode(pose, True)


# --- the taught frame -----------------------------------------------------------------------


def test_taught_frame_maps_cell_points_to_base_points() -> None:
    homing = make_homing()  # P1 (1, 2, 0.5); X_c = y_b, Y_c = z_b
    transform = ros.taught_frame(homing, "tracker_base", "cell", 1_765_700_000.25)
    cdr = ros.tf_static_cdr([transform])
    message: Any = ros.TYPESTORE.deserialize_cdr(cdr, ros.TF_MESSAGE)
    (t,) = message.transforms
    assert (t.header.frame_id, t.child_frame_id) == ("tracker_base", "cell")
    assert (t.header.stamp.sec, t.header.stamp.nanosec) == (1_765_700_000, 250_000_000)
    r = t.transform.rotation
    rotation = Rotation.from_quat([r.x, r.y, r.z, r.w])
    origin = np.array(
        [t.transform.translation.x, t.transform.translation.y, t.transform.translation.z]
    )
    # p_b = R p_c + P1, for P2 = 0.5 X_c and P3 = 0.2 X_c + 0.3 Y_c
    for p_c, point in (((0.5, 0.0, 0.0), homing.p2), ((0.2, 0.3, 0.0), homing.p3)):
        expected = np.array(point.position.as_tuple())
        assert np.allclose(rotation.apply(p_c) + origin, expected, atol=1e-12, rtol=0)
    assert np.allclose(origin, homing.p1.position.as_tuple(), atol=0, rtol=0)


# --- diagnostics ----------------------------------------------------------------------------


def _core() -> TrackerCore:
    info = ServiceInfo(zid="z", host="h", pid=1, started_at=datetime.now(timezone.utc))
    return TrackerCore(
        "tracker", "vive1", HomingParams(avg_samples=3), loss_timeout_s=0.5,
        calibration_path="c.json", service=info, version="test",
    )  # fmt: skip


def _decoded(status: Status, rate: float) -> Any:
    cdr = ros.diagnostics_cdr([ros.diagnostic_status(status, rate)], 100.0)
    message: Any = ros.TYPESTORE.deserialize_cdr(cdr, ros.DIAGNOSTIC_ARRAY)
    (decoded,) = message.status
    return decoded


def test_diagnostics_follow_tracking_and_commands() -> None:
    core = _core()
    never = _decoded(core.status(0.0), 0.0)
    assert (never.level, never.message) == (ros.WARN, "no sample yet")
    assert never.name == "tracker_homing: vive1" and never.hardware_id == "vive1"
    core.sample(Sample((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), 10.0), 1.0, 10.0)
    ok = _decoded(core.status(1.0), 250.0)
    assert (ok.level, ok.message) == (ros.OK, "raw, not homed")
    assert {kv.key: kv.value for kv in ok.values} == {
        "frame": "raw",
        "home_done": "False",
        "zero_done": "False",
        "teach_point_order": "0",
        "waiting_for_avg": "False",
        "frame_valid": "True",
        "tracking": "ok",
        "rate_hz": "250.0",
        "poses_not_sent": "0",
    }
    core.command(Request("teach"), None, 1.0, 10.0)
    averaging = _decoded(core.status(1.0), 0.0)
    assert averaging.message == "averaging teach P1 (0/3)"
    core.command(Request("teach"), None, 1.0, 10.0)  # refused: busy
    warned = _decoded(core.status(1.0), 0.0)
    assert warned.level == ros.WARN and "last teach failed (busy)" in warned.message
    core.tick(2.0, 11.0)  # no sample for 1 s > 0.5 s
    lost = _decoded(core.status(2.0), 0.0)
    assert (lost.level, lost.message) == (ros.ERROR, "tracking lost")


def test_diagnostics_say_when_the_homed_frame_is_not_valid() -> None:
    core = _core()
    core.sample(Sample((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), 10.0), 1.0, 10.0)
    drifted = ReferenceStatus(
        tracker="ref", mode="watch", state="drifted", drift_mm=12.0, drift_deg=0.1, correction=None
    )
    status = core.status(1.0).model_copy(
        update={"home_done": True, "frame_valid": False, "reference": drifted}
    )
    decoded = _decoded(status, 0.0)
    assert decoded.level == ros.ERROR
    assert (
        decoded.message == "homed frame not valid: reference ref drifted; poses are not published"
    )
    assert {kv.key: kv.value for kv in decoded.values}["frame_valid"] == "False"


# --- Trigger --------------------------------------------------------------------------------


def test_trigger_request_bytes() -> None:
    request = ros.TYPESTORE.types["std_srvs/srv/Trigger_Request"](
        structure_needs_at_least_one_member=0
    )
    cdr = ros.serialize(request, "std_srvs/srv/Trigger_Request")
    assert cdr == b"\x00\x01\x00\x00\x00"  # the placeholder byte rosidl adds to an empty struct
    assert ros.is_trigger_request(cdr) and ros.is_trigger_request(cdr + b"\x00\x00\x00")
    for garbage in (b"", b"\x00\x01", b"\xff\xff\x00\x00\x00", cdr + b"\x00" * 60, b"x" * 10_000):
        assert not ros.is_trigger_request(garbage)


def test_trigger_response_carries_ok_and_the_sentence() -> None:
    refused = failure("teach", "moved", "the tracker moved during the window: hold it still")
    decoded: Any = ros.TYPESTORE.deserialize_cdr(
        ros.trigger_response_cdr(refused), "std_srvs/srv/Trigger_Response"
    )
    assert decoded.success is False and decoded.message == refused.message


def test_verify_outside_tolerance_is_not_a_success() -> None:
    th = TrackerHoming(HomingParams(avg_samples=2))
    assert th.load(CalibrationState(homing=make_homing()), HomingParams(avg_samples=100)).ok
    p1 = make_homing().p1.position.as_tuple()
    results = []
    for offset_mm in (0.5, 5.0):  # the tolerance is 2 mm
        assert th.start_verify(0.0, VerifyTarget(point=1)) is None
        sample = Sample((p1[0] + offset_mm * 1e-3, p1[1], p1[2]), (1.0, 0.0, 0.0, 0.0))
        finished = None
        for _ in range(2):
            _pose, finished = th.feed(sample, 0.1)
        assert isinstance(finished, VerifyResult), finished
        results.append(finished)
    assert [ros.trigger_success(r) for r in results] == [True, False]
    assert math.isclose(results[1].deviation_mm, 5.0, rel_tol=1e-9)


# --- PoseStamped in (--ros2-input) -------------------------------------------------------


@pytest.mark.parametrize("big_endian", [False, True])
def test_pose_stamped_in_gives_the_raw_sample(big_endian: bool) -> None:
    q = Rotation.from_euler("zyx", [30, -10, 5], degrees=True).as_quat()  # x y z w
    cdr = pose_stamped_cdr(
        (0.1, -2.0, 3.5), tuple(q), 1765700000, 125_000_000, b"mocap", big_endian
    )
    sample = ros.pose_stamped_sample(cdr, seq=41)
    assert isinstance(sample, Sample)
    assert sample.position == (0.1, -2.0, 3.5)
    assert np.allclose(sample.orientation, (q[3], q[0], q[1], q[2]), atol=1e-15)
    assert sample.stamp == pytest.approx(1765700000.125, abs=1e-6) and sample.seq == 41


def test_pose_stamped_with_a_zero_stamp_has_none() -> None:
    sample = ros.pose_stamped_sample(pose_stamped_cdr((0, 0, 0), (0, 0, 0, 1), 0, 0))
    assert isinstance(sample, Sample) and sample.stamp is None and sample.seq is None


@pytest.mark.parametrize(
    ("cdr", "reason"),
    [
        (b"", "ros2_bad_cdr"),
        (b"\x00\x01\x00\x00\x05", "ros2_bad_cdr"),
        (pose_stamped_cdr((1, 2, 3), (0, 0, 0, 1), 5, 0)[:-4], "ros2_bad_cdr"),
        (b"\x00\x01\x00\x00" + struct.pack("<iII", 5, 0, 2**31) + bytes(64), "ros2_bad_cdr"),
        (b"\x00\x07\x00\x00" + bytes(80), "ros2_bad_cdr"),  # an encapsulation nobody uses
        (pose_stamped_cdr((1, 2, 3), (0, 0, 0, 1), 5, 0, frame=b"\xff\xfe"), "ros2_bad_cdr"),
        (pose_stamped_cdr((1, 2, 3), (0, 0, 0, 2), 5, 0), "bad_quaternion_norm"),
        (pose_stamped_cdr((math.nan, 2, 3), (0, 0, 0, 1), 5, 0), "non_finite"),
        (pose_stamped_cdr((1e8, 2, 3), (0, 0, 0, 1), 5, 0), "bad_position"),
    ],
)
def test_malformed_pose_stamped_gives_its_reason(cdr: bytes, reason: str) -> None:
    assert ros.pose_stamped_sample(cdr) == reason


@given(st.sampled_from([b"", b"\x00\x01\x00\x00", b"\x00\x00\x00\x00"]), st.binary(max_size=200))
@settings(max_examples=500, deadline=None)
def test_any_bytes_give_a_sample_or_a_reason(header: bytes, data: bytes) -> None:
    result = ros.pose_stamped_sample(header + data)
    assert isinstance(result, Sample | str)
