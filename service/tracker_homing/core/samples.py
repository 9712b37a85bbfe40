"""Raw-sample validation (contract §5): bytes in, a :class:`Sample` or a reject reason out.

No pydantic on this path: it runs once per sample. A sample carries either an
``orientation`` quaternion (norm within 1e-3 of 1, normalised here) or a
``rotmat`` (a rotation within 1e-3, converted to a quaternion). Position
coordinates beyond ±MAX_ABS_POSITION_M are refused (``bad_position``): they could
overflow later. :func:`check_pose` holds the value checks; every input path
(this parser, the MAVLink decoder) ends with it, so the paths cannot diverge.
"""

from __future__ import annotations

import math
from typing import Any

import orjson

from .rotations import Mat3, Quat, Vec3, matrix_to_quat

MAX_PAYLOAD_BYTES = 65_536
NORM_TOLERANCE = 1e-3
MAX_ABS_POSITION_M = 1e7
"""Largest accepted |coordinate| of a raw position [m]; larger ones are ``bad_position``.

10,000 km holds every real cell and even Earth-centred coordinates, while keeping every sum
and zero offset far from overflow and within float64 resolution of a micrometre."""
MAX_ABS_STAMP_S = 1e11
"""Largest accepted |stamp| [s]; raw stamps are UNIX seconds (1.7e9 in 2026, 1e11 is the year
5138). A larger one is ``stamp_not_seconds``: today's time in milliseconds is 1.7e12, in
microseconds 1.7e15, in nanoseconds 1.7e18."""

# Reject reasons, counted by the service in `status`.
TOO_LARGE = "too_large"
NOT_JSON = "not_json"
NON_FINITE = "non_finite"
NOT_OBJECT = "not_object"
BAD_POSITION = "bad_position"
BAD_ORIENTATION = "bad_orientation"
BAD_QUATERNION_NORM = "bad_quaternion_norm"
NOT_ROTATION = "not_rotation"
BAD_STAMP = "bad_stamp"
STAMP_NOT_SECONDS = "stamp_not_seconds"
BAD_SEQ = "bad_seq"
REJECT_REASONS = (
    TOO_LARGE,
    NOT_JSON,
    NON_FINITE,
    NOT_OBJECT,
    BAD_POSITION,
    BAD_ORIENTATION,
    BAD_QUATERNION_NORM,
    NOT_ROTATION,
    BAD_STAMP,
    STAMP_NOT_SECONDS,
    BAD_SEQ,
)


class Sample:
    """An accepted raw pose: ``position`` p_b [m], ``orientation`` q_b,tr (unit, w x y z)."""

    __slots__ = ("orientation", "position", "seq", "stamp")

    def __init__(
        self, position: Vec3, orientation: Quat, stamp: float | None = None, seq: int | None = None
    ) -> None:
        self.position = position
        self.orientation = orientation
        self.stamp = stamp
        self.seq = seq


class _Reject(Exception):
    def __init__(self, reason: str) -> None:
        self.reason = reason


def _number(value: Any, reason: str) -> float:
    kind = type(value)
    if kind is float:
        result: float = value
    elif kind is int:
        result = float(value)
    else:
        raise _Reject(reason)
    if not math.isfinite(result):
        raise _Reject(NON_FINITE)
    return result


def _position(obj: Any) -> Vec3:
    if type(obj) is not dict:
        raise _Reject(BAD_POSITION)
    try:
        return (
            _number(obj["x"], BAD_POSITION),
            _number(obj["y"], BAD_POSITION),
            _number(obj["z"], BAD_POSITION),
        )
    except KeyError:
        raise _Reject(BAD_POSITION) from None


def _quaternion(obj: Any) -> Quat:
    if type(obj) is not dict:
        raise _Reject(BAD_ORIENTATION)
    try:
        return (
            _number(obj["w"], BAD_ORIENTATION),
            _number(obj["x"], BAD_ORIENTATION),
            _number(obj["y"], BAD_ORIENTATION),
            _number(obj["z"], BAD_ORIENTATION),
        )
    except KeyError:
        raise _Reject(BAD_ORIENTATION) from None


def _rotmat(obj: Any) -> Mat3:
    if type(obj) is not list or len(obj) != 3:
        raise _Reject(BAD_ORIENTATION)
    rows = []
    for row in obj:
        if type(row) is not list or len(row) != 3:
            raise _Reject(BAD_ORIENTATION)
        a, b, c = (_number(v, BAD_ORIENTATION) for v in row)
        rows.append((a, b, c))
    return (rows[0], rows[1], rows[2])


def check_pose(
    position: Vec3,
    orientation: Quat | Mat3,
    stamp: float | None = None,
    seq: int | None = None,
) -> Sample | str:
    """The value checks of every input path: a :class:`Sample`, or the reject reason.

    ``position`` p_b [m]; ``orientation`` q_b,tr (w, x, y, z) or R_b,tr (3x3,
    row-major). ``non_finite`` for a NaN or infinity; ``bad_position`` for a
    coordinate beyond ±MAX_ABS_POSITION_M; ``stamp_not_seconds`` for a stamp [s] beyond
    ±MAX_ABS_STAMP_S (milliseconds or nanoseconds); ``bad_quaternion_norm`` for a quaternion
    whose norm is off 1 by more than NORM_TOLERANCE (else it is normalised);
    ``not_rotation`` for a matrix whose columns are not orthonormal or whose
    determinant is not +1 within NORM_TOLERANCE (else its quaternion is taken).
    """
    x, y, z = position
    if len(orientation) == 4:
        numbers: tuple[float, ...] = orientation
    else:
        numbers = (*orientation[0], *orientation[1], *orientation[2])
    if not all(math.isfinite(v) for v in (x, y, z, *numbers)):
        return NON_FINITE
    if max(abs(x), abs(y), abs(z)) > MAX_ABS_POSITION_M:
        return BAD_POSITION
    if stamp is not None and not abs(stamp) < MAX_ABS_STAMP_S:
        return STAMP_NOT_SECONDS if math.isfinite(stamp) else NON_FINITE
    if len(orientation) == 4:
        w, qx, qy, qz = orientation
        norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
        if abs(norm - 1.0) > NORM_TOLERANCE:
            return BAD_QUATERNION_NORM
        return Sample(position, (w / norm, qx / norm, qy / norm, qz / norm), stamp, seq)
    (a, b, c), (d, e, f), (g, h, i) = orientation
    # Columns must be orthonormal and det(R) = +1, each within the tolerance.
    gram = (
        a * a + d * d + g * g - 1.0,
        b * b + e * e + h * h - 1.0,
        c * c + f * f + i * i - 1.0,
        a * b + d * e + g * h,
        a * c + d * f + g * i,
        b * c + e * f + h * i,
        a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) - 1.0,
    )
    if not all(abs(v) <= NORM_TOLERANCE for v in gram):
        return NOT_ROTATION
    return Sample(position, matrix_to_quat(orientation), stamp, seq)


def _common_sample(doc: dict[str, Any]) -> Sample | None:
    """The hot path: a sample of float coordinates and quaternion, a float stamp or none and
    an int seq or none, every check passed. None sends ``doc`` through the full checks,
    which give the reason of a reject (or accept the rarer shapes: ints, ``rotmat``).

    It accepts exactly what the full checks accept for such a sample, with the same
    values: NaN and infinities fail the range and norm comparisons and fall through.
    """
    try:
        position, quat = doc["position"], doc["orientation"]
        x, y, z = position["x"], position["y"], position["z"]
        w, qx, qy, qz = quat["w"], quat["x"], quat["y"], quat["z"]
    except (KeyError, TypeError):  # missing, or not objects
        return None
    stamp, seq = doc.get("stamp"), doc.get("seq")
    if not (
        "rotmat" not in doc
        and type(position) is dict
        and type(quat) is dict
        and type(x) is float
        and type(y) is float
        and type(z) is float
        and type(w) is float
        and type(qx) is float
        and type(qy) is float
        and type(qz) is float
        and (stamp is None or (type(stamp) is float and abs(stamp) < MAX_ABS_STAMP_S))
        and (seq is None or (type(seq) is int and 0 <= seq < 2**63))
        and abs(x) <= MAX_ABS_POSITION_M
        and abs(y) <= MAX_ABS_POSITION_M
        and abs(z) <= MAX_ABS_POSITION_M
    ):
        return None
    norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    if not abs(norm - 1.0) <= NORM_TOLERANCE:
        return None
    return Sample((x, y, z), (w / norm, qx / norm, qy / norm, qz / norm), stamp, seq)


def _invalid_json_reason(payload: bytes, error: orjson.JSONDecodeError) -> str:
    """Why orjson refused ``payload``: ``non_finite`` for NaN, Infinity or a number that
    overflows a double, else ``not_json``. O(1): it reads orjson's error and the bytes where
    parsing stopped, never parses again."""
    if error.msg.startswith("number is infinity"):
        return NON_FINITE
    value_expected = error.msg.endswith("expected a JSON value") or error.msg.startswith("no digit")
    if value_expected and payload[error.pos : error.pos + 3] in (b"NaN", b"Inf"):
        return NON_FINITE
    return NOT_JSON


def parse_raw(payload: bytes, max_bytes: int = MAX_PAYLOAD_BYTES) -> Sample | str:
    """A validated :class:`Sample`, or the reason (one of ``REJECT_REASONS``) it was dropped."""
    if len(payload) > max_bytes:
        return TOO_LARGE
    try:
        doc = orjson.loads(payload)
    except orjson.JSONDecodeError as error:
        return _invalid_json_reason(payload, error)
    if type(doc) is not dict:
        return NOT_OBJECT
    common = _common_sample(doc)
    if common is not None:
        return common
    try:
        position = _position(doc.get("position"))
        quat = doc.get("orientation")
        matrix = doc.get("rotmat")
        if (quat is None) == (matrix is None):
            raise _Reject(BAD_ORIENTATION)
        orientation = _quaternion(quat) if matrix is None else _rotmat(matrix)
        stamp = doc.get("stamp")
        if stamp is not None:
            stamp = _number(stamp, BAD_STAMP)
        seq = doc.get("seq")
        if seq is not None and (type(seq) is not int or not 0 <= seq < 2**63):
            raise _Reject(BAD_SEQ)
    except _Reject as reject:
        return reject.reason
    return check_pose(position, orientation, stamp, seq)
