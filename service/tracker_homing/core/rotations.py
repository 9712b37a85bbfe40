"""Rotations: quaternions, matrices, ZYX Euler angles, averages and spreads.

Conventions (contract §3): quaternions are Hamilton ``(w, x, y, z)``; matrices are
row-major 3x3 and rotate column vectors (``R_ab`` maps frame-b vectors into
frame a); Euler angles are ``(gamma, beta, alpha)`` in degrees with
``R = Rz(gamma) @ Ry(beta) @ Rx(alpha)``.

The per-sample functions work on plain Python floats (tuples), which is faster
than numpy for a single 3x3; the window functions (means and spreads) use numpy.
"""

from __future__ import annotations

import math
from math import atan2, cos, degrees, hypot, sin

import numpy as np
import numpy.typing as npt

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]
FloatArray = npt.NDArray[np.float64]

IDENTITY_QUAT: Quat = (1.0, 0.0, 0.0, 0.0)
IDENTITY_MAT: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

# Below this |cos(beta)| the ZYX decomposition is at gimbal lock and alpha is set to 0.
_GIMBAL_COS = 1e-12


def quat_multiply(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a ⊗ b`` (apply b first, then a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conjugate(q: Quat) -> Quat:
    """Inverse of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def quat_normalize(q: Quat) -> Quat:
    """Unit quaternion with ``w >= 0`` (the sign contract §3 asks for on output)."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def quat_to_matrix(q: Quat) -> Mat3:
    """Rotation matrix of a unit quaternion."""
    w, x, y, z = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return (
        (1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)),
        (2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)),
        (2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)),
    )


def matrix_to_quat(r: Mat3 | FloatArray) -> Quat:
    """Unit quaternion (``w >= 0``) of a rotation matrix (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (
        (float(r[0][0]), float(r[0][1]), float(r[0][2])),
        (float(r[1][0]), float(r[1][1]), float(r[1][2])),
        (float(r[2][0]), float(r[2][1]), float(r[2][2])),
    )
    trace = r00 + r11 + r22
    if trace >= r00 and trace >= r11 and trace >= r22:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 >= r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    return quat_normalize(q)


def matrix_to_zyx_deg(r: Mat3) -> Vec3:
    """ZYX Euler angles ``(gamma, beta, alpha)`` [deg] of a rotation matrix.

    beta ∈ [-90, 90]; gamma, alpha ∈ (-180, 180]; at gimbal lock alpha = 0.
    alpha is solved after gamma, so the angles rebuild the matrix to rounding
    error even next to gimbal lock.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, _r21, _r22) = r
    cos_beta = hypot(r00, r10)
    beta = atan2(-r20, cos_beta)
    if cos_beta < _GIMBAL_COS:
        gamma = atan2(-r01, r11)
        alpha = 0.0
    else:
        gamma = atan2(r10, r00)
        sg, cg = sin(gamma), cos(gamma)
        alpha = atan2(sg * r02 - cg * r12, cg * r11 - sg * r01)
    # Once per sample: gamma and alpha to degrees in (-180, 180], written out.
    gamma_deg, alpha_deg = degrees(gamma), degrees(alpha)
    return (
        180.0 if gamma_deg <= -180.0 else gamma_deg,
        degrees(beta),
        180.0 if alpha_deg <= -180.0 else alpha_deg,
    )


def zyx_deg_to_matrix(gamma: float, beta: float, alpha: float) -> Mat3:
    """``Rz(gamma) @ Ry(beta) @ Rx(alpha)`` with angles in degrees."""
    g, b, a = math.radians(gamma), math.radians(beta), math.radians(alpha)
    cg, sg = math.cos(g), math.sin(g)
    cb, sb = math.cos(b), math.sin(b)
    ca, sa = math.cos(a), math.sin(a)
    return (
        (cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa),
        (sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa),
        (-sb, cb * sa, cb * ca),
    )


def rotation_error(r: FloatArray) -> float:
    """How far ``r`` is from a rotation: max of |RᵀR − I| and |det R − 1|."""
    orth = float(np.max(np.abs(r.T @ r - np.eye(3))))
    return max(orth, abs(float(np.linalg.det(r)) - 1.0))


def chordal_mean(rotations: FloatArray) -> FloatArray:
    """Chordal L2 mean of rotations ``(N, 3, 3)``: the rotation nearest their sum.

    SVD projection of the summed matrices onto SO(3) (det = +1); equal to
    Markley's quaternion eigenvector average and blind to quaternion signs.
    """
    u, _s, vt = np.linalg.svd(rotations.sum(axis=0))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    result: FloatArray = u @ np.diag([1.0, 1.0, d]) @ vt
    return result


def angles_to_deg(rotations: FloatArray, reference: FloatArray) -> FloatArray:
    """Angle [deg] of each rotation ``(N, 3, 3)`` relative to ``reference``."""
    rel = np.einsum("ji,njk->nik", reference, rotations)
    sin_x2 = np.stack(
        (rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]),
        axis=1,
    )
    sin_angle = 0.5 * np.linalg.norm(sin_x2, axis=1)
    cos_angle = 0.5 * (np.trace(rel, axis1=1, axis2=2) - 1.0)
    angles: FloatArray = np.degrees(np.arctan2(sin_angle, cos_angle))
    return angles


def rms_angle_deg(rotations: FloatArray, reference: FloatArray) -> float:
    """RMS angle [deg] of rotations ``(N, 3, 3)`` to ``reference``."""
    return float(np.sqrt(np.mean(angles_to_deg(rotations, reference) ** 2)))


def rms_distance(points: FloatArray, reference: FloatArray) -> float:
    """RMS distance of points ``(N, 3)`` to ``reference`` (same unit as the points)."""
    return float(np.sqrt(np.mean(np.sum((points - reference) ** 2, axis=1))))


def quats_to_matrices(quats: FloatArray) -> FloatArray:
    """Rotation matrices ``(N, 3, 3)`` of unit quaternions ``(N, 4)`` in ``(w, x, y, z)`` order."""
    w, x, y, z = quats[:, 0], quats[:, 1], quats[:, 2], quats[:, 3]
    out = np.empty((quats.shape[0], 3, 3))
    out[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[:, 0, 1] = 2.0 * (x * y - w * z)
    out[:, 0, 2] = 2.0 * (x * z + w * y)
    out[:, 1, 0] = 2.0 * (x * y + w * z)
    out[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[:, 1, 2] = 2.0 * (y * z - w * x)
    out[:, 2, 0] = 2.0 * (x * z - w * y)
    out[:, 2, 1] = 2.0 * (y * z + w * x)
    out[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return out
