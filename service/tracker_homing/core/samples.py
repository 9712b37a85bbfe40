"""A raw sample (contract §5) and the value checks every input path ends with.

A sample carries an orientation quaternion (norm within 1e-3 of 1, normalised here) or a
rotation matrix (within 1e-3, converted to a quaternion). Position coordinates beyond
±MAX_ABS_POSITION_M are refused (``bad_position``): they could overflow later.
:func:`check_pose` holds the value checks; every reader of the wire (the JSON reader
``wire.raw_json``, the MAVLink and ROS 2 decoders) ends with it, so the paths cannot diverge.
The reject reasons are named here, the readers' own (``not_json``, ``too_large``, ...) among
them, so that the status counts them under one list.
"""

from __future__ import annotations

import math

from .rotations import Mat3, Quat, Vec3, matrix_to_quat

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
