"""MAVLink ``VISION_POSITION_ESTIMATE`` (id 102) encode/decode, pure (no sockets).

Every byte is packed and parsed by pymavlink's generated MAVLink 2 module
(``pymavlink.dialects.v20.common``), used directly: ``pymavlink.mavutil`` is
avoided because it keeps process-wide state (it writes ``MAVLINK_DIALECT`` and,
on the first MAVLink 2 byte it sees, ``MAVLINK20`` into ``os.environ`` and swaps
its module-level dialect). The MAVLink 2 parser reads MAVLink 1 (magic 0xFE)
and MAVLink 2 (0xFD) frames alike; MAVLink 1 frames are written with pymavlink's
``force_mavlink1``. (pymavlink reads ``MAV_IGNORE_CRC`` from the environment at
import; leave it unset.) Frames are cut out of each datagram here (start byte,
length, signature flag) and decoded by pymavlink one by one, so that a broken
frame does not take the good frames after it down with it (see :class:`MavlinkDecoder`).

Conventions on input (contract §7), chosen per socket:

- ``rexygen``: ``x, y, z`` = p_b in **millimetres**; ``covariance[0..8]`` =
  R_b,tr **row by row** (r00, r01, r02, r10, …, r22); roll/pitch/yaw ignored.
- ``standard``: ``x, y, z`` = p_b in **metres**; ``roll, pitch, yaw`` in radians,
  aerospace ZYX: R_b,tr = Rz(yaw) · Ry(pitch) · Rx(roll); covariance ignored.

``covariance`` and ``reset_counter`` are MAVLink 2 extension fields: a strict
MAVLink 1 sender (C library, pymavlink's v10 dialect, ``mavutil`` without
``MAVLINK20``) sends only the 32-byte base payload, which pymavlink decodes with
the extensions zero-filled. So a REXYGEN-convention frame is dropped as
``no_rotation`` when it is a MAVLink 1 frame shorter than the nine matrix
entries, when ``covariance[0]`` is NaN (MAVLink's "covariance unknown" marker,
i.e. a standard-convention sender) or when all nine entries are zero (the
default). MAVLink 1 frames that do carry the extensions (pymavlink's
``force_mavlink1`` packs them) are decoded in full. A MAVLink 2 payload cut
short is legal (trailing zero bytes are stripped) and zero-filled as the spec says.

A decoded pose then goes through :func:`tracker_homing.core.samples.check_pose`,
the same value checks as a raw sample on Zenoh (finite, |coordinate| within
MAX_ABS_POSITION_M, a rotation within NORM_TOLERANCE), with the same reasons.

Signed MAVLink 2 frames are decoded like unsigned ones: no key is configured,
so the signature is not checked (as PX4 and pymavlink do without a key); the
input authenticates nothing, protect its port. A MAVLink 2 frame with any other
incompatibility flag set is dropped (``bad_frame``), as the MAVLink spec requires.

The component's presence is announced by :func:`encode_heartbeat` (``HEARTBEAT``,
MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE).

Output to an autopilot is the standard meaning (metres, roll/pitch/yaw rad,
``covariance[0] = NaN`` and the other 20 entries 0 when no covariance is
configured, ``reset_counter``), either as is (``frame='none'``) or converted as
ROS/mavros do (``frame='enu-to-ned'``), treating F_c as a world frame ENU
(x east/forward, y north/left, z up) and the tracker as a body frame FLU
(x forward, y left, z up)::

    T   = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]    # world: v_ned = T v_enu
    T_b = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]   # body:  v_flu = T_b v_frd
    p_ned       = T p_enu = (y, x, -z)_enu
    R_ned,frd   = T · R_enu,flu · T_b

T and T_b are symmetric involutions, so the inverse is the same formula:
p_enu = T p_ned and R_enu,flu = T · R_ned,frd · T_b (:func:`ned_to_enu`).
A covariance, when configured, is sent as given (state it in the output frame).
"""

from __future__ import annotations

import math
import re
import struct
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

from pymavlink.dialects.v20 import common as mavlink2

from ..core.rotations import (
    Mat3,
    Quat,
    Vec3,
    mat_multiply,
    matrix_to_zyx_deg,
    quat_to_matrix,
    zyx_deg_to_matrix,
)
from ..core.samples import BAD_POSITION, NON_FINITE, NOT_ROTATION, check_pose

Convention = Literal["rexygen", "standard"]
OutFrame = Literal["enu-to-ned", "none"]
CONVENTIONS: tuple[Convention, ...] = ("rexygen", "standard")
OUT_FRAMES: tuple[OutFrame, ...] = ("enu-to-ned", "none")

MSG_ID_VISION_POSITION_ESTIMATE = 102
MM_PER_M = 1000.0
# MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY: the usual component id of a vision source.
DEFAULT_SYSID = 1
DEFAULT_COMPID = 197

# Reject reasons (strings, counted by reason in `status`).
BAD_FRAME = "bad_frame"  # not a MAVLink frame, truncated, bad length/flags, empty datagram
BAD_CRC = "bad_crc"
OTHER_MESSAGE = "other_message"  # a valid frame of another message id
NO_ROTATION = "no_rotation"  # rexygen convention: the frame carries no rotation matrix
REJECT_REASONS = (
    BAD_FRAME,
    BAD_CRC,
    OTHER_MESSAGE,
    NON_FINITE,
    BAD_POSITION,
    NOT_ROTATION,
    NO_ROTATION,
)

T_ENU_NED: Mat3 = ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))
T_FLU_FRD: Mat3 = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))

_MAGIC_V1: int = mavlink2.PROTOCOL_MARKER_V1  # 0xFE
_MAGIC_V2: int = mavlink2.PROTOCOL_MARKER_V2  # 0xFD
_HEADER_V1: int = mavlink2.HEADER_LEN_V1  # start byte included
_HEADER_V2: int = mavlink2.HEADER_LEN_V2
_SIGNED: int = mavlink2.MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN: int = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
_START_BYTE = re.compile(b"[\xfd\xfe]")
# Payload offsets: usec (8) + x, y, z, roll, pitch, yaw (6 x 4) = 32; covariance[0..8] ends at 68.
_BASE_PAYLOAD_LEN = 32
_MATRIX_END = _BASE_PAYLOAD_LEN + 9 * 4
_COV_LEN = 21
_UINT64_MAX = 2**64 - 1


# --- frames and angles ---------------------------------------------------------------------


def enu_to_ned(position: Vec3, rotmat: Mat3) -> tuple[Vec3, Mat3]:
    """World ENU→NED and body FLU→FRD: ``((y, x, -z), T · R · T_b)`` (see module docstring)."""
    x, y, z = position
    return (y, x, -z), mat_multiply(mat_multiply(T_ENU_NED, rotmat), T_FLU_FRD)


def ned_to_enu(position: Vec3, rotmat: Mat3) -> tuple[Vec3, Mat3]:
    """Inverse of :func:`enu_to_ned` (the same involution): ``((y, x, -z), T · R · T_b)``."""
    return enu_to_ned(position, rotmat)


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> Mat3:
    """``Rz(yaw) · Ry(pitch) · Rx(roll)``, angles in radians."""
    return zyx_deg_to_matrix(math.degrees(yaw), math.degrees(pitch), math.degrees(roll))


def matrix_to_rpy(rotmat: Mat3) -> Vec3:
    """``(roll, pitch, yaw)`` [rad] with R = Rz(yaw) Ry(pitch) Rx(roll); pitch ∈ [-π/2, π/2]."""
    yaw, pitch, roll = matrix_to_zyx_deg(rotmat)
    return (math.radians(roll), math.radians(pitch), math.radians(yaw))


def _as_matrix(orientation: Quat | Mat3) -> Mat3:
    """Rotation matrix of a quaternion (w, x, y, z) or a row-major 3x3 matrix."""
    if len(orientation) == 4:
        return quat_to_matrix(orientation)
    return orientation


def check_convention(convention: str) -> Convention:
    """``convention`` itself when known; ValueError otherwise."""
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown MAVLink convention {convention!r}: use rexygen or standard")
    return convention


def check_out_frame(frame: str) -> OutFrame:
    """``frame`` itself when known; ValueError otherwise."""
    if frame not in OUT_FRAMES:
        raise ValueError(f"unknown MAVLink output frame {frame!r}: use enu-to-ned or none")
    return frame


# --- decoding ------------------------------------------------------------------------------


def _covariance_on_wire(msg: Any) -> bool:
    """False for a MAVLink 1 frame whose payload stops before covariance[8]."""
    buf = msg.get_msgbuf()
    if not buf:  # built in Python, not decoded: every field is there
        return True
    return bool(buf[0] != _MAGIC_V1 or msg.get_header().mlen >= _MATRIX_END)


def decode_vision_position_estimate(
    msg: Any, convention: Convention
) -> tuple[Vec3, Quat, int] | str:
    """``(p_b [m], q_b,tr (w, x, y, z) unit, usec)`` of a pymavlink VISION_POSITION_ESTIMATE.

    Or the reject reason: ``no_rotation`` (rexygen convention, see the module
    docstring), ``non_finite`` for a NaN or infinite angle, or one of
    :func:`~tracker_homing.core.samples.check_pose` (``non_finite``,
    ``bad_position``, ``stamp_not_seconds`` for a ``usec`` that is not microseconds since
    the epoch, ``not_rotation``). ``usec`` 0 means no stamp.
    """
    x, y, z = float(msg.x), float(msg.y), float(msg.z)
    usec = int(msg.usec)
    stamp = usec * 1e-6 if usec else None
    if convention == "standard":
        roll, pitch, yaw = float(msg.roll), float(msg.pitch), float(msg.yaw)
        if not (math.isfinite(roll) and math.isfinite(pitch) and math.isfinite(yaw)):
            return NON_FINITE
        result = check_pose((x, y, z), rpy_to_matrix(roll, pitch, yaw), stamp)
    else:
        if not _covariance_on_wire(msg):
            return NO_ROTATION
        c = [float(v) for v in msg.covariance[:9]]
        if math.isnan(c[0]) or not any(c):
            return NO_ROTATION
        matrix: Mat3 = ((c[0], c[1], c[2]), (c[3], c[4], c[5]), (c[6], c[7], c[8]))
        result = check_pose((x / MM_PER_M, y / MM_PER_M, z / MM_PER_M), matrix, stamp)
    if isinstance(result, str):
        return result
    return result.position, result.orientation, usec


@dataclass(frozen=True, slots=True)
class DecodedPose:
    """An accepted pose: ``position`` p_b [m], ``orientation`` q_b,tr (w, x, y, z), sender ids."""

    sysid: int
    compid: int
    position: Vec3
    orientation: Quat
    usec: int
    mavlink_version: int


@dataclass(frozen=True, slots=True)
class Rejection:
    """A dropped frame or datagram; sender ids are None when the frame did not decode."""

    reason: str
    sysid: int | None = None
    compid: int | None = None
    msg_id: int | None = None


def _unknown_ids(buf: bytes | bytearray) -> tuple[int, int, int]:
    """``(sysid, compid, msg_id)`` from the raw header of a frame pymavlink does not know."""
    if buf[0] == _MAGIC_V1:
        return buf[3], buf[4], buf[5]
    return buf[5], buf[6], buf[7] | (buf[8] << 8) | (buf[9] << 16)


def _frame_end(datagram: bytes, start: int) -> int:
    """Where the frame whose start byte is at ``start`` ends, by its header; beyond
    ``len(datagram)`` when the frame (or its header) is cut short."""
    if start + 3 > len(datagram):
        return len(datagram) + 1
    if datagram[start] == _MAGIC_V1:
        return start + _HEADER_V1 + datagram[start + 1] + 2
    signature = _SIGNATURE_LEN if datagram[start + 2] & _SIGNED else 0
    return start + _HEADER_V2 + datagram[start + 1] + 2 + signature


def _next_start(datagram: bytes, pos: int) -> int:
    """Index of the first MAVLink start byte at or after ``pos`` (``len(datagram)`` if none)."""
    found = _START_BYTE.search(datagram, pos)
    return len(datagram) if found is None else found.start()


class MavlinkDecoder:
    """Datagram bytes in, poses and counted rejections out; never raises on any bytes.

    One UDP datagram holds whole frames, one or several; a frame never spans
    datagrams. Each frame decodes on its own: bytes that are not a frame are
    skipped up to the next start byte, and when a frame fails (bad CRC, cut
    short by the end of the datagram, a foreign incompatibility flag) the search
    resumes at the byte after its start byte, so a good frame after a broken one
    is still found. Inside a broken frame's bytes only a frame whose CRC checks
    is taken (not one of a message id pymavlink does not know: its CRC cannot be
    checked). Re-scanning is bounded: once the failed frames of a datagram span
    more bytes than the datagram holds, the rest of it is dropped (a hostile
    datagram costs no more than a good one of the same size).

    A datagram adds at most one framing rejection (``bad_crc`` when a CRC failed,
    else ``bad_frame``) however much garbage it holds. ``counts`` totals the
    rejections by reason, ``other_message_ids`` the foreign frames by message id.
    Not thread-safe: one decoder per receiving thread.
    """

    def __init__(self, convention: Convention = "rexygen") -> None:
        self.convention = check_convention(convention)
        self.counts: Counter[str] = Counter()
        self.other_message_ids: Counter[int] = Counter()
        self._parser = mavlink2.MAVLink(None)  # decodes single frames (CRC, fields)

    def _frames(self, datagram: bytes) -> tuple[list[Any], str | None]:
        """The frames pymavlink decodes in ``datagram`` and the framing failure, if any."""
        frames: list[Any] = []
        failure: str | None = None
        budget = len(datagram)  # bytes of failed frames that may be re-scanned
        rescan_end = 0  # bytes before this lie inside a failed frame
        pos = 0
        while pos < len(datagram):
            start = _next_start(datagram, pos)
            if start > pos:
                failure = failure or BAD_FRAME
            if start == len(datagram):
                break
            end = _frame_end(datagram, start)
            if end > len(datagram) or (
                datagram[start] == _MAGIC_V2 and datagram[start + 2] & ~_SIGNED  # foreign flag
            ):
                failure = failure or BAD_FRAME
            else:
                try:
                    frame = self._parser.decode(bytearray(datagram[start:end]))
                except mavlink2.MAVError as exc:
                    failure = BAD_CRC if "CRC" in str(exc) else failure or BAD_FRAME
                else:
                    # Inside a failed frame only a CRC-checked frame is taken, and the
                    # CRC of a message id pymavlink does not know cannot be checked.
                    if start >= rescan_end or not isinstance(frame, mavlink2.MAVLink_unknown):
                        frames.append(frame)
                        pos = end
                        continue
                    failure = failure or BAD_FRAME
            rescan_end = max(rescan_end, min(end, len(datagram)))
            budget -= min(end, len(datagram)) - start
            if budget < 0:
                break
            pos = start + 1
        return frames, failure

    def feed(self, datagram: bytes) -> list[DecodedPose | Rejection]:
        """Decode one datagram (see the class docstring)."""
        out: list[DecodedPose | Rejection] = []
        try:
            frames, framing = self._frames(datagram)
        except Exception:  # pymavlink raises MAVError on bad frames; never let others escape
            frames, framing = [], BAD_FRAME
        if not datagram:
            framing = BAD_FRAME
        for frame in frames:
            out.append(self._frame(frame))
        if framing is not None:
            out.append(Rejection(framing))
        for item in out:
            if isinstance(item, Rejection):
                self.counts[item.reason] += 1
        return out

    def _frame(self, frame: Any) -> DecodedPose | Rejection:
        if isinstance(frame, mavlink2.MAVLink_unknown):
            sysid, compid, msg_id = _unknown_ids(frame.get_msgbuf())
            self.other_message_ids[msg_id] += 1
            return Rejection(OTHER_MESSAGE, sysid, compid, msg_id)
        sysid, compid, msg_id = frame.get_srcSystem(), frame.get_srcComponent(), frame.get_msgId()
        if msg_id != MSG_ID_VISION_POSITION_ESTIMATE:
            self.other_message_ids[msg_id] += 1
            return Rejection(OTHER_MESSAGE, sysid, compid, msg_id)
        try:
            result = decode_vision_position_estimate(frame, self.convention)
        except (ValueError, ArithmeticError):  # belt and braces: counted, never raised
            result = NON_FINITE
        if isinstance(result, str):
            return Rejection(result, sysid, compid, msg_id)
        position, orientation, usec = result
        version = 1 if frame.get_msgbuf()[0] == _MAGIC_V1 else 2
        return DecodedPose(sysid, compid, position, orientation, usec, version)


# --- encoding ------------------------------------------------------------------------------


def _pack(
    fields: Sequence[float],
    covariance: Sequence[float],
    usec: int,
    reset_counter: int,
    mavlink_version: int,
    sysid: int,
    compid: int,
    seq: int,
) -> bytes:
    if mavlink_version not in (1, 2):
        raise ValueError(f"mavlink_version must be 1 or 2, got {mavlink_version!r}")
    if len(covariance) != _COV_LEN:
        raise ValueError(f"covariance needs {_COV_LEN} entries, got {len(covariance)}")
    if not 0 <= usec <= _UINT64_MAX:
        raise ValueError(f"usec out of uint64 range: {usec}")
    packer = mavlink2.MAVLink(None, srcSystem=sysid & 0xFF, srcComponent=compid & 0xFF)
    packer.seq = seq & 0xFF
    x, y, z, roll, pitch, yaw = fields
    msg = mavlink2.MAVLink_vision_position_estimate_message(
        usec, x, y, z, roll, pitch, yaw, list(covariance), reset_counter & 0xFF
    )
    try:
        return bytes(msg.pack(packer, force_mavlink1=mavlink_version == 1))
    except (OverflowError, struct.error) as exc:
        raise ValueError(f"a value does not fit VISION_POSITION_ESTIMATE (float32): {exc}") from exc


def encode_heartbeat(
    *, sysid: int = DEFAULT_SYSID, compid: int = DEFAULT_COMPID, seq: int = 0
) -> bytes:
    """A MAVLink 2 ``HEARTBEAT`` of an onboard companion component: type
    MAV_TYPE_ONBOARD_CONTROLLER, autopilot MAV_AUTOPILOT_INVALID (not a flight
    controller), base and custom mode 0, system status MAV_STATE_ACTIVE.
    ``seq`` wraps modulo 256."""
    packer = mavlink2.MAVLink(None, srcSystem=sysid & 0xFF, srcComponent=compid & 0xFF)
    packer.seq = seq & 0xFF
    msg = mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink2.MAV_AUTOPILOT_INVALID,
        0,
        0,
        mavlink2.MAV_STATE_ACTIVE,
        3,
    )
    return bytes(msg.pack(packer))


def encode_vision_position_estimate(
    position_m: Vec3,
    quat: Quat,
    usec: int,
    reset_counter: int = 0,
    covariance: Sequence[float] | None = None,
    frame: OutFrame = "enu-to-ned",
    *,
    sysid: int = DEFAULT_SYSID,
    compid: int = DEFAULT_COMPID,
    seq: int = 0,
) -> bytes:
    """A MAVLink 2 frame for an autopilot: standard meaning, metres and radians.

    ``position_m``/``quat`` are p_c [m] and q_c,tr (w, x, y, z); ``frame`` is
    ``'enu-to-ned'`` (apply :func:`enu_to_ned`) or ``'none'``. Without a
    ``covariance`` (21 floats, upper triangle of the 6x6, row-major) the message
    carries ``covariance[0] = NaN`` and zeros elsewhere. ``reset_counter`` and
    ``seq`` wrap modulo 256. ValueError when a value does not fit.
    """
    rotmat = quat_to_matrix(quat)
    if check_out_frame(frame) == "enu-to-ned":
        position_m, rotmat = enu_to_ned(position_m, rotmat)
    cov = [math.nan] + [0.0] * (_COV_LEN - 1) if covariance is None else list(covariance)
    fields = (*position_m, *matrix_to_rpy(rotmat))
    return _pack(fields, cov, usec, reset_counter, 2, sysid, compid, seq)


def encode_rexygen(
    position_m: Vec3,
    orientation: Quat | Mat3,
    usec: int,
    *,
    mavlink_version: int = 2,
    sysid: int = DEFAULT_SYSID,
    compid: int = DEFAULT_COMPID,
    seq: int = 0,
    reset_counter: int = 0,
) -> bytes:
    """A REXYGEN-convention frame: x, y, z = p_b in mm; covariance[0..8] = R_b,tr row by row.

    ``orientation`` is q_b,tr (w, x, y, z) or R_b,tr (3x3 row-major); roll, pitch,
    yaw and covariance[9..20] are 0. With ``mavlink_version=1`` the frame is
    MAVLink 1 carrying the extension fields (as pymavlink's ``force_mavlink1``
    packs them), since a base MAVLink 1 payload has no room for the matrix.
    """
    r = _as_matrix(orientation)
    cov = [*r[0], *r[1], *r[2]] + [0.0] * (_COV_LEN - 9)
    fields = (
        position_m[0] * MM_PER_M,
        position_m[1] * MM_PER_M,
        position_m[2] * MM_PER_M,
        0.0,
        0.0,
        0.0,
    )
    return _pack(fields, cov, usec, reset_counter, mavlink_version, sysid, compid, seq)


def encode_standard(
    position_m: Vec3,
    orientation: Quat | Mat3,
    usec: int,
    *,
    mavlink_version: int = 2,
    sysid: int = DEFAULT_SYSID,
    compid: int = DEFAULT_COMPID,
    seq: int = 0,
    reset_counter: int = 0,
) -> bytes:
    """A standard-convention frame of a raw pose, no frame change: metres, roll/pitch/yaw rad.

    ``covariance[0] = NaN`` (unknown). ``mavlink_version=1`` gives MAVLink 1 framing.
    """
    fields = (*position_m, *matrix_to_rpy(_as_matrix(orientation)))
    cov = [math.nan] + [0.0] * (_COV_LEN - 1)
    return _pack(fields, cov, usec, reset_counter, mavlink_version, sysid, compid, seq)


def encode_raw_pose(
    position_m: Vec3,
    orientation: Quat | Mat3,
    usec: int,
    convention: Convention,
    *,
    mavlink_version: int = 2,
    sysid: int = DEFAULT_SYSID,
    compid: int = DEFAULT_COMPID,
    seq: int = 0,
) -> bytes:
    """:func:`encode_rexygen` or :func:`encode_standard` by ``convention`` (for the simulator)."""
    encode = encode_rexygen if check_convention(convention) == "rexygen" else encode_standard
    return encode(
        position_m,
        orientation,
        usec,
        mavlink_version=mavlink_version,
        sysid=sysid,
        compid=compid,
        seq=seq,
    )
