"""Frame from three points and the homed-pose transform (contract §3).

``p_b``: position in the base-station frame F_b [m]; ``R_bc``: rotation of the
taught frame F_c into F_b; ``(p0, R0)``: zero offset taken in F_c (or F_b before
homing).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from ..contract.payloads import FrameQuality
from .rotations import (
    IDENTITY_QUAT,
    FloatArray,
    Mat3,
    Quat,
    Vec3,
    matrix_to_quat,
    quat_conjugate,
    quat_multiply,
)


class FrameRejected(Exception):
    """The points do not define a frame; ``code`` is ``too_close`` or ``collinear``."""

    def __init__(self, code: Literal["too_close", "collinear"], message: str) -> None:
        super().__init__(message)
        self.code: Literal["too_close", "collinear"] = code
        self.message = message


def check_distance(p1: FloatArray, p: FloatArray, name: str, min_distance_m: float) -> float:
    """Distance |P1P| [m]; raises ``too_close`` below ``min_distance_m``."""
    distance = float(np.linalg.norm(p - p1))
    if distance < min_distance_m:
        raise FrameRejected(
            "too_close",
            f"{name} is {distance * 1000:.1f} mm from P1; it must be at least "
            f"{min_distance_m * 1000:.1f} mm away. Move the tracker further and teach {name} "
            "again.",
        )
    return distance


def frame_quality(
    p1: FloatArray, p2: FloatArray, p3: FloatArray, min_distance_m: float, min_angle_deg: float
) -> FrameQuality:
    """Quality figures of P1, P2, P3; raises :class:`FrameRejected` when they define no frame."""
    d12 = check_distance(p1, p2, "P2", min_distance_m)
    d13 = check_distance(p1, p3, "P3", min_distance_m)
    u, v = (p2 - p1) / d12, (p3 - p1) / d13
    angle = math.degrees(math.atan2(float(np.linalg.norm(np.cross(u, v))), float(u @ v)))
    if min(angle, 180.0 - angle) < min_angle_deg:
        raise FrameRejected(
            "collinear",
            f"P3 is {angle:.1f} deg from the X axis (P1->P2); it must be at least "
            f"{min_angle_deg:.1f} deg off that line. Move the tracker to the +Y side and teach P3 "
            "again.",
        )
    return FrameQuality(p1_p2_m=d12, p1_p3_m=d13, angle_deg=angle)


def frame_from_points(p1: FloatArray, p2: FloatArray, p3: FloatArray) -> FloatArray:
    """``R_bc`` whose columns are F_c's axes in F_b: X along P1→P2, Y towards P3."""
    x = (p2 - p1) / np.linalg.norm(p2 - p1)
    z = np.cross(x, p3 - p1)
    z = z / np.linalg.norm(z)
    y = np.cross(z, x)
    r_bc: FloatArray = np.column_stack((x, y, z))
    return r_bc


class PoseTransform:
    """Maps a raw pose (p_b, q_b,tr) to the output pose; precomputed for the hot path.

    ``p_out = R_bcᵀ (p_b − P1) − p0`` and ``R_out = R_bcᵀ R_b,tr R0ᵀ``, written as
    ``p_out = A p_b − t`` and ``q_out = q_a ⊗ q_b,tr ⊗ q0*``.
    """

    __slots__ = ("_a", "_q_left", "_q_right", "_t")

    def __init__(
        self,
        r_bc: FloatArray | None = None,
        p1: FloatArray | None = None,
        p0: FloatArray | None = None,
        r0: FloatArray | None = None,
    ) -> None:
        a = np.eye(3) if r_bc is None else r_bc.T
        origin = np.zeros(3) if p1 is None else p1
        offset = np.zeros(3) if p0 is None else p0
        t = a @ origin + offset
        rows = [(float(row[0]), float(row[1]), float(row[2])) for row in a]
        self._a: Mat3 = (rows[0], rows[1], rows[2])
        self._t = (float(t[0]), float(t[1]), float(t[2]))
        self._q_left: Quat = IDENTITY_QUAT if r_bc is None else matrix_to_quat(a)
        self._q_right: Quat = IDENTITY_QUAT if r0 is None else quat_conjugate(matrix_to_quat(r0))

    def parts(self) -> tuple[Mat3, Vec3, Quat, Quat]:
        """``(A, t, q_a, q0*)``: ``p_out = A p_b − t``, ``q_out = q_a ⊗ q_b,tr ⊗ q0*``."""
        return self._a, self._t, self._q_left, self._q_right

    def apply(self, p: Vec3, q: Quat) -> tuple[Vec3, Quat]:
        """Output position [m] and quaternion (not yet sign-normalised) of a raw pose."""
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._a
        x, y, z = p
        tx, ty, tz = self._t
        p_out = (
            a00 * x + a01 * y + a02 * z - tx,
            a10 * x + a11 * y + a12 * z - ty,
            a20 * x + a21 * y + a22 * z - tz,
        )
        return p_out, quat_multiply(quat_multiply(self._q_left, q), self._q_right)
