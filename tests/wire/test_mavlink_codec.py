"""tracker_homing.wire.mavlink_codec against pymavlink-built frames and scipy (contract §7).

Input frames are packed here with pymavlink directly (never with the encoder
under test) and output frames are parsed here with pymavlink directly; expected
rotations come from ``scipy.spatial.transform``. MAVLink floats are float32, so
expected values are the float32 roundings and rotations agree to 1e-6.
"""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc
from scipy.spatial.transform import Rotation

from support.strategies import PROPERTY_SETTINGS, FloatArray, QuatTuple, positions, unit_quaternions
from tracker_homing.core.rotations import Mat3, quat_to_matrix
from tracker_homing.core.samples import MAX_ABS_POSITION_M
from tracker_homing.wire.mavlink_codec import (
    Convention,
    DecodedPose,
    MavlinkDecoder,
    Rejection,
    decode_vision_position_estimate,
    encode_raw_pose,
    encode_rexygen,
    encode_standard,
    encode_vision_position_estimate,
    ned_to_enu,
)
from tracker_homing.wire.raw_json import parse_raw

ROT_TOL = 1e-6  # float32 matrix entries / angles
T_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
T_FRD = np.diag([1.0, -1.0, -1.0])
NAN_COV = [math.nan] + [0.0] * 20
VPE_CRC_EXTRA = mavlink2.MAVLink_vision_position_estimate_message.crc_extra


def f32(value: float) -> float:
    """The float32 rounding of ``value``, as MAVLink carries it."""
    return float(np.float32(value))


def vpe_frame(
    usec: int,
    xyz: tuple[float, float, float],
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
    covariance: list[float] | None = None,
    *,
    version: int = 2,
    sysid: int = 42,
    compid: int = 7,
    reset_counter: int = 0,
) -> bytes:
    """A VISION_POSITION_ESTIMATE frame packed by pymavlink itself.

    ``version``: 2 (MAVLink 2), 1 (MAVLink 1 framing, extensions included, as
    pymavlink's force_mavlink1 packs them) or 0 (strict MAVLink 1: the v10 dialect,
    32-byte base payload without covariance and reset_counter).
    """
    if version == 0:
        mav1 = mavlink1.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        return bytes(mav1.vision_position_estimate_encode(usec, *xyz, *rpy).pack(mav1))
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    cov = covariance if covariance is not None else [0.0] * 21
    msg = mav.vision_position_estimate_encode(usec, *xyz, *rpy, cov, reset_counter)
    return bytes(msg.pack(mav, force_mavlink1=version == 1))


def rexygen_frame(p_m: FloatArray, r: FloatArray, version: int = 2, **kw: Any) -> bytes:
    """REXYGEN convention by hand: mm, row-major matrix in covariance[0..8]."""
    cov = [float(v) for v in r.reshape(9)] + [0.0] * 12
    xyz = (float(p_m[0]) * 1000.0, float(p_m[1]) * 1000.0, float(p_m[2]) * 1000.0)
    return vpe_frame(123_456, xyz, covariance=cov, version=version, **kw)


def parse_one(frame: bytes) -> Any:
    """The single message pymavlink parses from ``frame``."""
    parser = mavlink2.MAVLink(None)
    msgs = parser.parse_buffer(frame)
    assert msgs is not None and len(msgs) == 1
    return msgs[0]


def only_pose(decoder: MavlinkDecoder, datagram: bytes) -> DecodedPose:
    out = decoder.feed(datagram)
    assert len(out) == 1 and isinstance(out[0], DecodedPose), out
    return out[0]


def only_reason(decoder: MavlinkDecoder, datagram: bytes) -> str:
    out = decoder.feed(datagram)
    assert len(out) == 1 and isinstance(out[0], Rejection), out
    return out[0].reason


def assert_rotation(q: QuatTuple, expected: FloatArray, tol: float = ROT_TOL) -> None:
    assert abs(math.sqrt(sum(c * c for c in q)) - 1.0) < 1e-12
    assert q[0] >= 0.0
    np.testing.assert_allclose(np.array(quat_to_matrix(q)), expected, atol=tol)


def as_mat3(r: FloatArray) -> Mat3:
    return (
        (float(r[0, 0]), float(r[0, 1]), float(r[0, 2])),
        (float(r[1, 0]), float(r[1, 1]), float(r[1, 2])),
        (float(r[2, 0]), float(r[2, 1]), float(r[2, 2])),
    )


def ref_matrix(q: QuatTuple) -> FloatArray:
    w, x, y, z = q
    return np.asarray(Rotation.from_quat([x, y, z, w]).as_matrix(), dtype=np.float64)


# --- REXYGEN convention --------------------------------------------------------------------


def test_rexygen_90_deg_about_z_and_millimetres() -> None:
    r = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    frame = vpe_frame(
        5_000_000,
        (1234.5, -250.0, 3.0),
        rpy=(1.0, -2.0, 3.0),  # ignored by the REXYGEN convention
        covariance=[float(v) for v in r.reshape(9)] + [0.0] * 12,
    )
    pose = only_pose(MavlinkDecoder("rexygen"), frame)
    assert pose.position == (f32(1234.5) / 1000.0, -0.25, 0.003)
    h = math.sqrt(0.5)
    np.testing.assert_allclose(pose.orientation, (h, 0.0, 0.0, h), atol=1e-12)
    assert (pose.usec, pose.sysid, pose.compid, pose.mavlink_version) == (5_000_000, 42, 7, 2)


@PROPERTY_SETTINGS
@given(q=unit_quaternions(), p=positions(), version=st.sampled_from([1, 2]))
def test_rexygen_matches_scipy(q: QuatTuple, p: FloatArray, version: int) -> None:
    r = ref_matrix(q)
    pose = only_pose(MavlinkDecoder("rexygen"), rexygen_frame(p, r, version=version))
    expected_p = tuple(f32(float(v) * 1000.0) / 1000.0 for v in p)
    assert pose.position == expected_p
    assert_rotation(pose.orientation, r)
    assert pose.mavlink_version == version


def test_rexygen_strict_mavlink1_frame_has_no_rotation() -> None:
    frame = vpe_frame(1, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), version=0)
    assert frame[0] == 0xFE and frame[1] == 32  # MAVLink 1, base payload only
    msg = parse_one(frame)
    # What pymavlink makes of the missing extension fields: zeros.
    assert list(msg.covariance) == [0.0] * 21 and msg.reset_counter == 0
    decoder = MavlinkDecoder("rexygen")
    assert only_reason(decoder, frame) == "no_rotation"
    assert decode_vision_position_estimate(msg, "rexygen") == "no_rotation"
    assert decoder.counts == {"no_rotation": 1}


def test_mavlink1_frame_cut_inside_the_matrix_has_no_rotation() -> None:
    # A MAVLink 1 payload of 44 bytes: base fields and r00, r01, r02 only (CRC made by pymavlink).
    payload = struct.pack("<Q6f3f", 1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)
    header = bytes([0xFE, len(payload), 0, 42, 7, 102])
    crc = mavlink2.x25crc(header[1:] + payload)
    crc.accumulate(bytes([mavlink2.MAVLink_vision_position_estimate_message.crc_extra]))
    frame = header + payload + struct.pack("<H", crc.crc)
    assert list(parse_one(frame).covariance[:3]) == [1.0, 0.0, 0.0]
    assert only_reason(MavlinkDecoder("rexygen"), frame) == "no_rotation"


def test_mavlink1_with_extensions_carries_the_matrix() -> None:
    r = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # 90 deg about X
    frame = rexygen_frame(np.array([0.5, 0.0, 0.0]), r, version=1)
    assert frame[0] == 0xFE and frame[1] == 117
    pose = only_pose(MavlinkDecoder("rexygen"), frame)
    assert pose.mavlink_version == 1
    assert_rotation(pose.orientation, r, 1e-12)


@pytest.mark.parametrize(
    ("cov9", "reason"),
    [
        ([0.0] * 9, "no_rotation"),  # covariance left at its default
        ([math.nan] + [0.0] * 8, "no_rotation"),  # MAVLink's "unknown covariance"
        ([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, math.inf], "non_finite"),
        ([1.0, 0.0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0, 1.0], "non_finite"),
        ([1.01, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "not_rotation"),
        ([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0], "not_rotation"),  # det = -1
        ([2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 2.0], "not_rotation"),
        # Huge but finite (float32's largest): the orthogonality sums must not overflow.
        ([3.4e38, 3.4e38, 0.0, 3.4e38, -3.4e38, 0.0, 0.0, 0.0, 1.0], "not_rotation"),
        ([3.4e38] * 9, "not_rotation"),
    ],
)
def test_rexygen_rejects(cov9: list[float], reason: str) -> None:
    frame = vpe_frame(1, (1.0, 2.0, 3.0), covariance=cov9 + [0.0] * 12)
    assert only_reason(MavlinkDecoder("rexygen"), frame) == reason


def test_rexygen_accepts_rotation_within_tolerance() -> None:
    cov9 = [1.0004, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    frame = vpe_frame(1, (1.0, 2.0, 3.0), covariance=cov9 + [0.0] * 12)
    assert_rotation(only_pose(MavlinkDecoder("rexygen"), frame).orientation, np.eye(3), 1e-3)


@pytest.mark.parametrize("convention", ["rexygen", "standard"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_position(convention: Convention, bad: float) -> None:
    cov = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] + [0.0] * 12
    frame = vpe_frame(1, (1.0, bad, 3.0), covariance=cov)
    decoder = MavlinkDecoder(convention)
    assert only_reason(decoder, frame) == "non_finite"


@pytest.mark.parametrize("convention", ["rexygen", "standard"])
@pytest.mark.parametrize("scale", [2.0, -2.0, 3.0e5])
def test_position_beyond_the_raw_bound(convention: Convention, scale: float) -> None:
    """The bound of every input path (MAX_ABS_POSITION_M): one coordinate beyond is refused."""
    metres = min(scale * MAX_ABS_POSITION_M, 3.0e38 / 1000.0)  # still a float32 in mm
    wire = metres * (1000.0 if convention == "rexygen" else 1.0)
    cov = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] + [0.0] * 12
    decoder = MavlinkDecoder(convention)
    for xyz in ((wire, 0.0, 0.0), (0.0, 0.0, wire)):
        assert only_reason(decoder, vpe_frame(1, xyz, covariance=cov)) == "bad_position"
    inside = 0.5 * MAX_ABS_POSITION_M * (1000.0 if convention == "rexygen" else 1.0)
    assert only_pose(decoder, vpe_frame(1, (0.0, inside, 0.0), covariance=cov))


@pytest.mark.parametrize("convention", ["rexygen", "standard"])
def test_a_usec_that_is_not_microseconds_is_stamp_not_seconds(convention: Convention) -> None:
    """``usec`` is microseconds since the epoch (1.7e15 in 2026); a sender that puts
    nanoseconds there (1.7e18: 1.7e12 s) is refused as on Zenoh, not passed on."""
    cov = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] + [0.0] * 12
    decoder = MavlinkDecoder(convention)
    now_ns = 1_765_700_000_125_000_000
    assert only_reason(decoder, vpe_frame(now_ns, (1.0, 2.0, 3.0), covariance=cov)) == (
        "stamp_not_seconds"
    )
    assert only_reason(decoder, vpe_frame(2**64 - 1, (1.0, 2.0, 3.0), covariance=cov)) == (
        "stamp_not_seconds"
    )
    now_us = now_ns // 1000
    assert only_pose(decoder, vpe_frame(now_us, (1.0, 2.0, 3.0), covariance=cov)).usec == now_us


@st.composite
def wire_poses(draw: st.DrawFn) -> tuple[tuple[float, float, float], list[float]]:
    """REXYGEN fields as float32: x, y, z [mm] (up to 3x the bound) and a 3x3 matrix
    near a rotation (perturbed up to 3e-3 per entry: either side of the tolerance)."""
    limit_mm = 3.0 * MAX_ABS_POSITION_M * 1000.0
    scale = draw(st.sampled_from([1e3, 1e6, limit_mm]))
    xyz = tuple(f32(draw(st.floats(-scale, scale))) for _ in range(3))
    q = draw(unit_quaternions())
    noise = draw(st.lists(st.floats(-3e-3, 3e-3), min_size=9, max_size=9))
    matrix = [f32(v + e) for v, e in zip(ref_matrix(q).reshape(9), noise, strict=True)]
    return (xyz[0], xyz[1], xyz[2]), matrix


@PROPERTY_SETTINGS
@given(pose=wire_poses())
def test_mavlink_and_zenoh_give_the_same_verdict(
    pose: tuple[tuple[float, float, float], list[float]],
) -> None:
    """A pose decoded from MAVLink and the same numbers as a Zenoh raw sample (JSON with
    ``rotmat``) are accepted alike, with the same values, or refused for the same reason."""
    xyz_mm, matrix = pose
    frame = vpe_frame(1, xyz_mm, covariance=matrix + [0.0] * 12)
    (result,) = MavlinkDecoder("rexygen").feed(frame)
    position_m = [v / 1000.0 for v in xyz_mm]
    doc = {
        "position": dict(zip("xyz", position_m, strict=True)),
        "rotmat": [matrix[0:3], matrix[3:6], matrix[6:9]],
    }
    raw = parse_raw(json.dumps(doc).encode())
    if isinstance(raw, str):
        assert isinstance(result, Rejection) and result.reason == raw
    else:
        assert isinstance(result, DecodedPose), result
        assert result.position == raw.position and result.orientation == raw.orientation


# --- standard convention -------------------------------------------------------------------


def test_standard_yaw_90_deg_in_metres_covariance_ignored() -> None:
    frame = vpe_frame(7, (1.5, -2.0, 0.25), (0.0, 0.0, math.pi / 2), covariance=NAN_COV)
    pose = only_pose(MavlinkDecoder("standard"), frame)
    assert pose.position == (1.5, -2.0, 0.25)
    h = math.sqrt(0.5)
    np.testing.assert_allclose(pose.orientation, (h, 0.0, 0.0, h), atol=1e-7)


@PROPERTY_SETTINGS
@given(
    rpy=st.tuples(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi)),
    p=positions(),
    version=st.sampled_from([0, 1, 2]),
)
def test_standard_matches_scipy(
    rpy: tuple[float, float, float], p: FloatArray, version: int
) -> None:
    xyz = (float(p[0]), float(p[1]), float(p[2]))
    frame = vpe_frame(9, xyz, rpy, covariance=[5.0] * 21 if version else None, version=version)
    pose = only_pose(MavlinkDecoder("standard"), frame)
    assert pose.position == tuple(f32(v) for v in xyz)
    roll, pitch, yaw = (f32(a) for a in rpy)
    # Intrinsic Z-Y'-X'': R = Rz(yaw) Ry(pitch) Rx(roll).
    expected = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    assert_rotation(pose.orientation, expected)
    assert pose.mavlink_version == (1 if version in (0, 1) else 2)


def test_standard_non_finite_angle() -> None:
    frame = vpe_frame(1, (1.0, 2.0, 3.0), (0.0, math.nan, 0.0))
    assert only_reason(MavlinkDecoder("standard"), frame) == "non_finite"


# --- framing, CRC, foreign messages --------------------------------------------------------


def good_rexygen(version: int = 2) -> bytes:
    return rexygen_frame(np.array([0.1, 0.2, 0.3]), np.eye(3), version=version)


@pytest.mark.parametrize("version", [1, 2])
def test_every_corrupted_byte_is_bad_crc(version: int) -> None:
    good = good_rexygen(version)
    header = 6 if version == 1 else 10
    decoder = MavlinkDecoder("rexygen")
    positions_to_flip = list(range(header, len(good)))  # payload and checksum
    for i in positions_to_flip:
        bad = bytearray(good)
        bad[i] ^= 0x5A
        assert only_reason(decoder, bytes(bad)) == "bad_crc", i
    assert decoder.counts == {"bad_crc": len(positions_to_flip)}


@pytest.mark.parametrize(
    "datagram",
    [b"", b"hello, not mavlink", b"\x00" * 64, good_rexygen()[:40], good_rexygen(1)[:-1]],
    ids=["empty", "text", "zeros", "truncated-v2", "truncated-v1"],
)
def test_garbage_is_bad_frame(datagram: bytes) -> None:
    decoder = MavlinkDecoder("rexygen")
    assert only_reason(decoder, datagram) == "bad_frame"
    # The parser is not left holding a partial frame: the next good one decodes alone.
    only_pose(decoder, good_rexygen())


def test_other_messages_are_counted_by_id() -> None:
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=4)
    heartbeat = bytes(mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav))
    unknown = bytearray(heartbeat)
    unknown[7:10] = (60000).to_bytes(3, "little")  # not in the common dialect
    assert 60000 not in mavlink2.mavlink_map
    decoder = MavlinkDecoder("rexygen")
    out = decoder.feed(heartbeat) + decoder.feed(bytes(unknown)) + decoder.feed(heartbeat)
    assert out == [
        Rejection("other_message", 3, 4, 0),
        Rejection("other_message", 3, 4, 60000),
        Rejection("other_message", 3, 4, 0),
    ]
    assert decoder.counts == {"other_message": 3}
    assert decoder.other_message_ids == {0: 2, 60000: 1}


def with_crc(frame: bytearray, crc_extra: int) -> bytes:
    """``frame`` with its checksum recomputed (pymavlink's x25crc), so only the edit is wrong."""
    crc = x25crc(bytes(frame[1:-2]))
    crc.accumulate(bytes([crc_extra]))
    frame[-2:] = crc.crc.to_bytes(2, "little")
    return bytes(frame)


def signed(frame_msg: Any, key: bytes) -> bytes:
    """``frame_msg`` packed by a pymavlink link that signs with ``key`` (MAVLink 2 signing)."""
    mav = mavlink2.MAVLink(None, srcSystem=42, srcComponent=7)
    mav.signing.secret_key = key
    mav.signing.link_id = 3
    mav.signing.timestamp = 123_456_789
    mav.signing.sign_outgoing = True
    return bytes(frame_msg.pack(mav))


def test_signed_frames_decode_with_the_signature_unchecked() -> None:
    """No key is configured: a signed frame is read like an unsigned one (as PX4 does)."""
    cov = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] + [0.0] * 12
    msg = mavlink2.MAVLink_vision_position_estimate_message(5, 100.0, 200.0, 300.0, 0, 0, 0, cov, 0)
    frame = signed(msg, bytes(range(32)))
    assert (
        frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED
        and len(frame)
        == len(vpe_frame(5, (100.0, 200.0, 300.0), covariance=cov, sysid=42))
        + mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
    )
    decoder = MavlinkDecoder("rexygen")
    assert only_pose(decoder, frame).position == (0.1, 0.2, 0.3)
    other_key = bytearray(frame)
    other_key[-6:] = bytes(6)  # a signature no key made: not checked either
    assert only_pose(decoder, bytes(other_key)).position == (0.1, 0.2, 0.3)
    corrupt = bytearray(frame)
    corrupt[12] ^= 0x10  # the payload: the CRC still guards it
    assert only_reason(decoder, bytes(corrupt)) == "bad_crc"
    out = decoder.feed(frame + good_rexygen())  # the signature block is framed as such
    assert [type(o).__name__ for o in out] == ["DecodedPose", "DecodedPose"]


@pytest.mark.parametrize("flag", [0x02, 0x04, 0x80, 0x03])
def test_unknown_incompat_flags_are_bad_frame(flag: int) -> None:
    """The MAVLink spec: a frame with an incompatibility flag the reader does not know is
    dropped, even with a good CRC; the good frame after it in the datagram still decodes."""
    good = bytearray(good_rexygen())
    flagged = bytearray(good)
    flagged[2] = flag
    if flag & mavlink2.MAVLINK_IFLAG_SIGNED:
        flagged += bytes(mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN)
        crc_end = len(flagged) - mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
        body = with_crc(flagged[:crc_end], VPE_CRC_EXTRA) + bytes(flagged[crc_end:])
    else:
        body = with_crc(flagged, VPE_CRC_EXTRA)
    decoder = MavlinkDecoder("rexygen")
    assert only_reason(decoder, body) == "bad_frame"
    out = decoder.feed(body + bytes(good))
    assert len(out) == 2 and isinstance(out[0], DecodedPose) and out[1] == Rejection("bad_frame")


@pytest.mark.parametrize(
    ("cut", "version", "reason"),
    [
        # A v2 frame cut to 20 bytes: its header's length runs into the next frame: bad CRC.
        (20, 2, "bad_crc"),
        (11, 2, "bad_crc"),
        # A v1 frame (with extensions) cut to 20 bytes: it would end beyond the datagram.
        (20, 1, "bad_frame"),
        (2, 2, "bad_frame"),  # a header cut short
        (1, 1, "bad_frame"),  # a lone start byte
    ],
)
def test_a_truncated_frame_does_not_hide_the_good_one_after_it(
    cut: int, version: int, reason: str
) -> None:
    good = rexygen_frame(np.array([0.4, 0.5, 0.6]), np.eye(3))
    truncated = good_rexygen(version)[:cut]
    decoder = MavlinkDecoder("rexygen")
    out = decoder.feed(truncated + good)
    assert len(out) == 2 and out[1] == Rejection(reason), out
    assert isinstance(out[0], DecodedPose) and out[0].position == (0.4, 0.5, 0.6)
    out = decoder.feed(good + truncated + good)  # between two good ones: both decode
    assert [type(o).__name__ for o in out] == ["DecodedPose", "DecodedPose", "Rejection"]
    assert decoder.counts == {reason: 2}


def test_inside_a_broken_frame_only_a_checked_frame_is_taken() -> None:
    """Re-scanning the bytes of a failed frame takes no frame whose CRC cannot be checked
    (an unknown message id): random payload bytes never pass for a foreign message."""
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=4)
    unknown = bytearray(mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav))
    unknown[7:10] = (60000).to_bytes(3, "little")  # a message id pymavlink does not know
    outer = bytearray(good_rexygen())
    outer[10 : 10 + len(unknown)] = unknown  # inside the payload: the outer CRC breaks
    decoder = MavlinkDecoder("rexygen")
    assert decoder.feed(bytes(outer)) == [Rejection("bad_crc")]
    assert decoder.other_message_ids == {}
    assert decoder.feed(bytes(unknown)) == [Rejection("other_message", 3, 4, 60000)]


def test_hostile_datagrams_of_start_bytes() -> None:
    """Datagrams that are all start bytes, or headers claiming the longest frames: one
    rejection each (the re-scanning stops once its budget is spent), nothing decoded."""
    decoder = MavlinkDecoder("rexygen")
    for datagram in (
        b"\xfd" * 65_507,
        b"\xfe" * 65_507,
        (b"\xfe\xf0" + b"\x00" * 250) * 259,  # MAVLink 1 headers, bad CRCs
        (b"\xfd\xff\x01" + b"\x00" * 264) * 245,  # signed MAVLink 2 headers, bad CRCs
    ):
        out = decoder.feed(datagram)
        assert len(out) == 1 and isinstance(out[0], Rejection), out[:3]
    only_pose(decoder, good_rexygen())


def test_several_frames_in_one_datagram() -> None:
    decoder = MavlinkDecoder("rexygen")
    out = decoder.feed(good_rexygen(2) + good_rexygen(1) + b"junk" + good_rexygen(2))
    assert [type(o).__name__ for o in out] == ["DecodedPose"] * 3 + ["Rejection"]
    assert out[3] == Rejection("bad_frame")


@PROPERTY_SETTINGS
@given(data=st.binary(max_size=600))
def test_random_bytes_never_raise(data: bytes) -> None:
    conventions: tuple[Convention, ...] = ("rexygen", "standard")
    for convention in conventions:
        decoder = MavlinkDecoder(convention)
        out = decoder.feed(data)
        assert all(isinstance(o, DecodedPose | Rejection) for o in out)
        assert sum(decoder.counts.values()) == sum(isinstance(o, Rejection) for o in out)


@PROPERTY_SETTINGS
@given(
    version=st.sampled_from([1, 2]),
    edits=st.lists(st.tuples(st.integers(0, 200), st.integers(0, 255)), max_size=6),
    cut=st.integers(0, 200),
    magic_junk=st.binary(max_size=40),
)
def test_mutated_frames_never_raise(
    version: int, edits: list[tuple[int, int]], cut: int, magic_junk: bytes
) -> None:
    frame = bytearray(good_rexygen(version))
    for index, value in edits:
        frame[index % len(frame)] = value
    data = bytes(frame[: max(1, len(frame) - cut % len(frame))])
    decoder = MavlinkDecoder("rexygen")
    decoder.feed(data)
    decoder.feed(bytes([0xFD if version == 2 else 0xFE]) + magic_junk)
    decoder.feed(data + magic_junk)
    only_pose(decoder, good_rexygen())  # and it still decodes a good frame afterwards


# --- encoders ------------------------------------------------------------------------------


@pytest.mark.parametrize("version", [1, 2])
def test_encode_rexygen_wire_fields(version: int) -> None:
    r = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    h = math.sqrt(0.5)
    for orientation in ((h, 0.0, 0.0, h), as_mat3(r)):
        frame = encode_rexygen(
            (0.25, -1.5, 2.0), orientation, 77, mavlink_version=version, sysid=9, compid=8
        )
        assert frame[0] == (0xFE if version == 1 else 0xFD)
        msg = parse_one(frame)
        assert (msg.get_srcSystem(), msg.get_srcComponent(), msg.usec) == (9, 8, 77)
        assert (msg.x, msg.y, msg.z) == (250.0, -1500.0, 2000.0)
        np.testing.assert_allclose(msg.covariance[:9], r.reshape(9), atol=1e-7)
        assert list(msg.covariance[9:]) == [0.0] * 12


@PROPERTY_SETTINGS
@given(
    q=unit_quaternions(),
    p=positions(),
    version=st.sampled_from([1, 2]),
    convention=st.sampled_from(["rexygen", "standard"]),
)
def test_encode_raw_pose_round_trip(
    q: QuatTuple, p: FloatArray, version: int, convention: Convention
) -> None:
    xyz = (float(p[0]), float(p[1]), float(p[2]))
    frame = encode_raw_pose(xyz, q, 1, convention, mavlink_version=version)
    pose = only_pose(MavlinkDecoder(convention), frame)
    np.testing.assert_allclose(pose.position, xyz, atol=1e-5)  # float32 of up to 10 m / 10 000 mm
    assert_rotation(pose.orientation, ref_matrix(q), 2e-6)
    assert pose.mavlink_version == version


def test_encode_standard_fields() -> None:
    frame = encode_standard((1.0, 2.0, 3.0), (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)), 5)
    msg = parse_one(frame)
    assert (msg.x, msg.y, msg.z) == (1.0, 2.0, 3.0)
    np.testing.assert_allclose((msg.roll, msg.pitch, msg.yaw), (0.0, 0.0, math.pi / 2), atol=1e-7)
    assert math.isnan(msg.covariance[0])


def test_autopilot_encoding_known_enu_to_ned() -> None:
    # Tracker axes equal F_c axes (FLU nose along +x = east): in NED the nose points east, yaw +90°.
    frame = encode_vision_position_estimate((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), 42, 5)
    assert frame[0] == 0xFD
    msg = parse_one(frame)
    assert (msg.x, msg.y, msg.z) == (2.0, 1.0, -3.0)
    np.testing.assert_allclose((msg.roll, msg.pitch, msg.yaw), (0.0, 0.0, math.pi / 2), atol=1e-7)
    assert msg.usec == 42 and msg.reset_counter == 5
    assert math.isnan(msg.covariance[0]) and list(msg.covariance[1:]) == [0.0] * 20
    # Nose north (yaw +90° in ENU) is yaw 0 in NED.
    h = math.sqrt(0.5)
    msg = parse_one(encode_vision_position_estimate((0.0, 0.0, 0.0), (h, 0.0, 0.0, h), 1))
    np.testing.assert_allclose((msg.roll, msg.pitch, msg.yaw), (0.0, 0.0, 0.0), atol=1e-7)
    # Rolled right (left wing up) by 30° is +30° about +x in FLU and roll +30° in FRD.
    c, s = math.cos(math.radians(15)), math.sin(math.radians(15))
    msg = parse_one(encode_vision_position_estimate((0.0, 0.0, 0.0), (c, s, 0.0, 0.0), 1))
    np.testing.assert_allclose(
        (msg.roll, msg.pitch, msg.yaw), (math.radians(30), 0.0, math.pi / 2), atol=1e-6
    )


@PROPERTY_SETTINGS
@given(q=unit_quaternions(), p=positions(), counter=st.integers(0, 1000))
def test_autopilot_encoding_matches_scipy_and_undoes(
    q: QuatTuple, p: FloatArray, counter: int
) -> None:
    xyz = (float(p[0]), float(p[1]), float(p[2]))
    msg = parse_one(encode_vision_position_estimate(xyz, q, 3, counter, None, "enu-to-ned"))
    assert (msg.x, msg.y, msg.z) == (f32(xyz[1]), f32(xyz[0]), f32(-xyz[2]))
    assert msg.reset_counter == counter % 256
    expected_ned = T_NED @ ref_matrix(q) @ T_FRD
    got_ned = Rotation.from_euler("ZYX", [msg.yaw, msg.pitch, msg.roll]).as_matrix()
    np.testing.assert_allclose(got_ned, expected_ned, atol=ROT_TOL)
    # The autopilot's view, decoded as a standard message and converted back, is the pose sent.
    pose = decode_vision_position_estimate(msg, "standard")
    assert not isinstance(pose, str)
    p_enu, r_enu = ned_to_enu(pose[0], quat_to_matrix(pose[1]))
    np.testing.assert_allclose(p_enu, xyz, atol=1e-6 * max(1.0, float(np.max(np.abs(p)))))
    np.testing.assert_allclose(np.array(r_enu), ref_matrix(q), atol=ROT_TOL)


@PROPERTY_SETTINGS
@given(q=unit_quaternions(), p=positions())
def test_autopilot_encoding_frame_none(q: QuatTuple, p: FloatArray) -> None:
    xyz = (float(p[0]), float(p[1]), float(p[2]))
    cov = [float(i) + 0.5 for i in range(21)]
    msg = parse_one(encode_vision_position_estimate(xyz, q, 3, 0, cov, "none"))
    assert (msg.x, msg.y, msg.z) == tuple(f32(v) for v in xyz)
    assert list(msg.covariance) == cov
    got = Rotation.from_euler("ZYX", [msg.yaw, msg.pitch, msg.roll]).as_matrix()
    np.testing.assert_allclose(got, ref_matrix(q), atol=ROT_TOL)


def test_encoder_errors() -> None:
    q = (1.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="21 entries"):
        encode_vision_position_estimate((0.0, 0.0, 0.0), q, 0, 0, [0.0] * 9)
    with pytest.raises(ValueError, match="output frame"):
        encode_vision_position_estimate((0.0, 0.0, 0.0), q, 0, 0, None, "ecef")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="float32"):
        encode_vision_position_estimate((1e300, 0.0, 0.0), q, 0)
    with pytest.raises(ValueError, match="uint64"):
        encode_rexygen((0.0, 0.0, 0.0), q, -1)
    with pytest.raises(ValueError, match="mavlink_version"):
        encode_standard((0.0, 0.0, 0.0), q, 0, mavlink_version=3)
    with pytest.raises(ValueError, match="convention"):
        MavlinkDecoder("ros")  # type: ignore[arg-type]


def test_importing_leaves_the_environment_alone() -> None:
    code = (
        "import os, tracker_homing.io.mavlink_udp, tracker_homing.wire.mavlink_codec;"
        "print(sorted(k for k in os.environ if k.startswith('MAVLINK')))"
    )
    env_keys = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, timeout=60
    ).stdout.strip()
    assert env_keys == "[]"
