"""The raw-sample JSON reader (contract §5): payload bytes in, a :class:`Sample` or a reject
reason out.

No pydantic on this path: it runs once per sample. A sample carries either an ``orientation``
quaternion or a ``rotmat``; the shape is read here and the values go through
:func:`~tracker_homing.core.samples.check_pose`, as every other reader's do.
"""

from __future__ import annotations

import math
from typing import Any

import orjson

from ..core.rotations import Mat3, Quat, Vec3
from ..core.samples import (
    BAD_ORIENTATION,
    BAD_POSITION,
    BAD_SEQ,
    BAD_STAMP,
    MAX_ABS_POSITION_M,
    MAX_ABS_STAMP_S,
    NON_FINITE,
    NORM_TOLERANCE,
    NOT_JSON,
    NOT_OBJECT,
    TOO_LARGE,
    Sample,
    check_pose,
)

MAX_PAYLOAD_BYTES = 65_536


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
