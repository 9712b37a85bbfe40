"""Poses for the console: the homed-pose and calibration payloads read back into F_b and F_c.

A homed pose is in F_c (``frame: homed``) or in F_b (``raw``), minus the zero offset when
``zero_done`` (SPEC 3: ``p_out = p_c - p0``, ``R_out = R_c,tr R0ᵀ``). The console undoes the
zero and the homing with the calibration in force, so that it draws everything in F_b and
shows the numbers in F_c. Payloads come from the network: anything malformed reads as None.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.rotations import FloatArray, matrix_to_quat, quat_to_matrix

POINT_NAMES = ("p1", "p2", "p3")


@dataclass(frozen=True)
class Pose:
    """A position [m] and a rotation matrix (3x3, rotates into the frame the pose is in)."""

    position: FloatArray
    rotation: FloatArray


@dataclass(frozen=True)
class PoseSample:
    """What the console uses of one homed-pose payload."""

    pose: Pose
    frame: str  # "raw" (F_b) or "homed" (F_c), before undoing the zero
    zero_done: bool
    zyx_deg: tuple[float, float, float]
    frame_valid: bool | None  # None when the service does not send it
    seq: int | None


@dataclass(frozen=True)
class ZeroOffset:
    """(p0, R0) and the frame it was taken in."""

    frame: str
    p0: FloatArray
    r0: FloatArray


@dataclass(frozen=True)
class Taught:
    """The calibration in force: the taught frame (R_bc, P1..P3 in F_b) and the zero offset."""

    r_bc: FloatArray | None
    points_b: tuple[FloatArray, FloatArray, FloatArray] | None
    zero: ZeroOffset | None

    @property
    def homed(self) -> bool:
        return self.r_bc is not None and self.points_b is not None


NOT_TAUGHT = Taught(None, None, None)


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def vector(doc: Any) -> FloatArray | None:
    """``{"x", "y", "z"}`` as an array, or None."""
    if not isinstance(doc, dict):
        return None
    values = [_finite(doc.get(k)) for k in "xyz"]
    if any(v is None for v in values):
        return None
    return np.array(values, dtype=float)


def _quaternion_matrix(doc: Any) -> FloatArray | None:
    if not isinstance(doc, dict):
        return None
    values = [_finite(doc.get(k)) for k in "wxyz"]
    if any(v is None for v in values):
        return None
    w, x, y, z = (float(v) for v in values if v is not None)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not 0.5 < norm < 1.5:
        return None
    return np.array(quat_to_matrix((w / norm, x / norm, y / norm, z / norm)), dtype=float)


def _rotation(doc: Any) -> FloatArray | None:
    """A 3x3 row-major list that is a rotation within 1e-3, or None."""
    if not isinstance(doc, list) or len(doc) != 3:
        return None
    rows: list[list[float]] = []
    for row in doc:
        if not isinstance(row, list) or len(row) != 3:
            return None
        values = [_finite(v) for v in row]
        if any(v is None for v in values):
            return None
        rows.append([float(v) for v in values if v is not None])
    matrix = np.array(rows, dtype=float)
    if not np.allclose(matrix @ matrix.T, np.eye(3), atol=1e-3) or np.linalg.det(matrix) <= 0:
        return None
    return matrix


def parse_pose(doc: Any) -> PoseSample | None:
    """A homed-pose payload (SPEC 5), or None when it is not one."""
    if not isinstance(doc, dict):
        return None
    position = vector(doc.get("position"))
    rotation = _rotation(doc.get("rotmat"))
    frame = doc.get("frame")
    zyx = doc.get("zyx_deg")
    if position is None or rotation is None or frame not in ("raw", "homed"):
        return None
    if not isinstance(zyx, list) or len(zyx) != 3:
        return None
    angles = [_finite(a) for a in zyx]
    if any(a is None for a in angles):
        return None
    gamma, beta, alpha = (float(a) for a in angles if a is not None)
    valid = doc.get("frame_valid")
    return PoseSample(
        pose=Pose(position, rotation),
        frame=str(frame),
        zero_done=doc.get("zero_done") is True,
        zyx_deg=(gamma, beta, alpha),
        frame_valid=valid if isinstance(valid, bool) else None,
        seq=seq if isinstance(seq := doc.get("seq"), int) and not isinstance(seq, bool) else None,
    )


def parse_calibration(doc: Any) -> Taught:
    """The calibration payload (the file's schema, SPEC 6); what is missing or bad is None."""
    if not isinstance(doc, dict):
        return NOT_TAUGHT
    r_bc: FloatArray | None = None
    points: tuple[FloatArray, FloatArray, FloatArray] | None = None
    homing = doc.get("homing")
    if isinstance(homing, dict):
        r_bc = _rotation(homing.get("r_bc"))
        windows = [homing.get(name) for name in POINT_NAMES]
        found = [vector(w.get("position")) if isinstance(w, dict) else None for w in windows]
        p1, p2, p3 = found
        if p1 is not None and p2 is not None and p3 is not None:
            points = (p1, p2, p3)
    zero: ZeroOffset | None = None
    zero_doc = doc.get("zero")
    if isinstance(zero_doc, dict) and zero_doc.get("frame") in ("raw", "homed"):
        p0 = vector(zero_doc.get("position"))
        r0 = _quaternion_matrix(zero_doc.get("orientation"))
        if p0 is not None and r0 is not None:
            zero = ZeroOffset(str(zero_doc["frame"]), p0, r0)
    if r_bc is None or points is None:
        r_bc, points = None, None
    return Taught(r_bc, points, zero)


def unzeroed(sample: PoseSample, taught: Taught) -> Pose | None:
    """The pose in the frame the service measured it in (F_c or F_b) before the zero offset.

    None when the sample is zeroed but the calibration shown has no zero of that frame
    (the calibration is being re-read after a change).
    """
    if not sample.zero_done:
        return sample.pose
    zero = taught.zero
    if zero is None or zero.frame != sample.frame:
        return None
    return Pose(sample.pose.position + zero.p0, sample.pose.rotation @ zero.r0)


def base_pose(sample: PoseSample, taught: Taught) -> Pose | None:
    """The tracker's pose in F_b (``p_b = R_bc p_c + P1``, ``R_b,tr = R_bc R_c,tr``), or None."""
    pose = unzeroed(sample, taught)
    if pose is None or sample.frame == "raw":
        return pose
    if taught.r_bc is None or taught.points_b is None:
        return None
    return Pose(taught.r_bc @ pose.position + taught.points_b[0], taught.r_bc @ pose.rotation)


def frame_c_in_b(taught: Taught) -> Pose | None:
    """F_c's pose in F_b: origin P1, axes the columns of R_bc."""
    if taught.r_bc is None or taught.points_b is None:
        return None
    return Pose(taught.points_b[0], taught.r_bc)


def frame_b_in_c(taught: Taught) -> Pose | None:
    """F_b's pose in F_c (the inverse of :func:`frame_c_in_b`): ``-R_bcᵀ P1``, ``R_bcᵀ``."""
    if taught.r_bc is None or taught.points_b is None:
        return None
    r_cb = taught.r_bc.T
    return Pose(-r_cb @ taught.points_b[0], r_cb)


def wxyz(rotation: FloatArray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a rotation matrix."""
    return matrix_to_quat(rotation)
