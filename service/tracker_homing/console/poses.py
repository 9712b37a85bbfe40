"""Poses for the console: the homed-pose and calibration payloads read back into F_b and F_c.

A homed pose is in F_c (``frame: homed``) or in F_b (``raw``), minus the zero offset when
``zero_done`` (SPEC 3: ``p_out = p_c - p0``, ``R_out = R_c,tr R0ᵀ``). The console undoes the
zero and the homing with the calibration in force, so that it draws everything in F_b and
shows the numbers in F_c. The payloads are read with the contract's models first
(:mod:`~tracker_homing.contract.reading`); here they become arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..contract.calibration import Calibration, FittedHoming, Homing
from ..contract.payloads import HomedPose, Quaternion, Vector3
from ..core.rotations import FloatArray, matrix_to_quat, quat_to_matrix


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
    frame_valid: bool
    seq: int


@dataclass(frozen=True)
class ZeroOffset:
    """(p0, R0) and the frame it was taken in."""

    frame: str
    p0: FloatArray
    r0: FloatArray


@dataclass(frozen=True)
class Taught:
    """The calibration in force: the taught frame (R_bc, its origin O_c in F_b), the points it
    was taught at in F_b (P1..P3, or the 3-32 points of a fitted frame) and the zero offset."""

    r_bc: FloatArray | None
    origin_b: FloatArray | None
    points_b: tuple[FloatArray, ...] | None
    zero: ZeroOffset | None

    @property
    def homed(self) -> bool:
        return self.r_bc is not None and self.origin_b is not None


NOT_TAUGHT = Taught(None, None, None, None)


def vector(v: Vector3) -> FloatArray:
    """A position as an array [m]."""
    return np.array(v.as_tuple(), dtype=float)


def _matrix(q: Quaternion) -> FloatArray:
    return np.array(quat_to_matrix(q.wxyz()), dtype=float)


def pose_sample(pose: HomedPose) -> PoseSample:
    """What the console uses of a homed pose (SPEC 5)."""
    gamma, beta, alpha = pose.zyx_deg
    return PoseSample(
        pose=Pose(vector(pose.position), np.array(pose.rotmat, dtype=float)),
        frame=pose.frame,
        zero_done=pose.zero_done,
        zyx_deg=(gamma, beta, alpha),
        frame_valid=pose.frame_valid,
        seq=pose.seq,
    )


def taught_of(calibration: Calibration) -> Taught:
    """The calibration in force (the file's schema, SPEC 6) as the console draws it."""
    homing, zero = calibration.homing, calibration.zero
    return Taught(
        r_bc=None if homing is None else np.array(homing.r_bc, dtype=float),
        origin_b=None if homing is None else vector(homing.origin),
        points_b=None if homing is None else _taught_points(homing),
        zero=None
        if zero is None
        else ZeroOffset(zero.frame, vector(zero.position), _matrix(zero.orientation)),
    )


def _taught_points(homing: Homing | FittedHoming) -> tuple[FloatArray, ...]:
    """Where the frame was taught in F_b: P1, P2, P3, or each point of a fitted frame."""
    if isinstance(homing, FittedHoming):
        return tuple(vector(point.window.position) for point in homing.points)
    return (vector(homing.p1.position), vector(homing.p2.position), vector(homing.p3.position))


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
    if taught.r_bc is None or taught.origin_b is None:
        return None
    return Pose(taught.r_bc @ pose.position + taught.origin_b, taught.r_bc @ pose.rotation)


def frame_c_in_b(taught: Taught) -> Pose | None:
    """F_c's pose in F_b: origin O_c (P1 of a three-point frame), axes the columns of R_bc."""
    if taught.r_bc is None or taught.origin_b is None:
        return None
    return Pose(taught.origin_b, taught.r_bc)


def frame_b_in_c(taught: Taught) -> Pose | None:
    """F_b's pose in F_c (the inverse of :func:`frame_c_in_b`): ``-R_bcᵀ O_c``, ``R_bcᵀ``."""
    if taught.r_bc is None or taught.origin_b is None:
        return None
    r_cb = taught.r_bc.T
    return Pose(-r_cb @ taught.origin_b, r_cb)


def wxyz(rotation: FloatArray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a rotation matrix."""
    return matrix_to_quat(rotation)
