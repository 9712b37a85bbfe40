"""Property tests of tracker_homing.core.geometry (frame from three points, homed pose: §3).

Expected values come from the known frame the points were built from and from
scipy.spatial.transform, not from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.strategies import (
    PROPERTY_SETTINGS,
    BaseFrame,
    FloatArray,
    QuatTuple,
    ThreePoints,
    base_frames,
    positions,
    rotation_matrices,
    scipy_rotation,
    three_point_sets,
    unit_quaternions,
)
from tracker_homing.core.geometry import (
    FrameRejected,
    PoseTransform,
    frame_from_points,
    frame_quality,
)

TOL = 1e-9
MIN_DISTANCE_M = 0.02
MIN_ANGLE_DEG = 5.0


def max_abs_diff(a: object, b: object) -> float:
    return float(np.max(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))))


def vec3(p: FloatArray) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def quat_out_matrix(q: QuatTuple) -> FloatArray:
    """Matrix of an output quaternion (w, x, y, z), which must be unit to 1e-9."""
    assert abs(math.sqrt(sum(c * c for c in q)) - 1.0) < TOL
    return np.asarray(scipy_rotation(q).as_matrix(), dtype=np.float64)


# --- frame from three points ------------------------------------------------------------------


@PROPERTY_SETTINGS
@given(three_point_sets())
def test_frame_from_points_recovers_r_bc(pts: ThreePoints) -> None:
    r_bc = frame_from_points(pts.p1, pts.p2, pts.p3)
    assert r_bc.shape == (3, 3)
    assert max_abs_diff(r_bc, pts.frame.r_bc) < TOL
    assert abs(float(np.linalg.det(r_bc)) - 1.0) < TOL
    # X is kept exactly along P1->P2; P3 is on the +Y side.
    x = (pts.p2 - pts.p1) / np.linalg.norm(pts.p2 - pts.p1)
    assert max_abs_diff(r_bc[:, 0], x) < 1e-12
    assert float(r_bc[:, 1] @ (pts.p3 - pts.p1)) > 0.0
    assert abs(float(r_bc[:, 2] @ (pts.p3 - pts.p1))) < TOL


@PROPERTY_SETTINGS
@given(three_point_sets())
def test_p3_on_the_minus_y_side_flips_y_and_z(pts: ThreePoints) -> None:
    """Mirroring P3 across the X axis turns the frame half a turn about X."""
    r = pts.frame.r_bc
    local = r.T @ (pts.p3 - pts.p1)
    p3_mirror = pts.p1 + r @ np.array([local[0], -local[1], 0.0])
    r_bc = frame_from_points(pts.p1, pts.p2, p3_mirror)
    assert max_abs_diff(r_bc, r @ np.diag([1.0, -1.0, -1.0])) < TOL


@PROPERTY_SETTINGS
@given(three_point_sets(), st.floats(min_value=-1.0, max_value=1.0))
def test_p3_only_fixes_the_plane(pts: ThreePoints, along_x: float) -> None:
    """Sliding P3 parallel to the X axis (staying on the +Y side) does not change the frame."""
    p3 = pts.p3 + along_x * pts.frame.r_bc[:, 0]
    assert max_abs_diff(frame_from_points(pts.p1, pts.p2, p3), pts.frame.r_bc) < TOL


# --- frame quality --------------------------------------------------------------------------


@PROPERTY_SETTINGS
@given(
    st.data(),
    st.floats(min_value=0.001, max_value=0.2),
    st.floats(min_value=0.5, max_value=30.0),
)
def test_frame_quality_figures(data: st.DataObject, min_d: float, min_angle: float) -> None:
    pts = data.draw(three_point_sets(min_distance_m=min_d, min_angle_deg=min_angle))
    q = frame_quality(pts.p1, pts.p2, pts.p3, min_d, min_angle)
    assert abs(q.p1_p2_m - pts.p1_p2_m) < TOL
    assert abs(q.p1_p3_m - pts.p1_p3_m) < TOL
    assert abs(q.angle_deg - pts.angle_deg) < TOL


def _point_at(frame: BaseFrame, distance: float, angle_deg: float) -> FloatArray:
    """P1 + R_bc (d cos θ, d sin θ, 0): a point in F_c's XY plane, θ from the +X axis."""
    t = math.radians(angle_deg)
    local = np.array([distance * math.cos(t), distance * math.sin(t), 0.0])
    point: FloatArray = frame.origin + frame.r_bc @ local
    return point


good_distance = st.floats(min_value=MIN_DISTANCE_M * 1.01, max_value=5.0)
short_distance = st.floats(min_value=0.0, max_value=MIN_DISTANCE_M * 0.99)
good_angle = st.floats(min_value=MIN_ANGLE_DEG + 0.1, max_value=180.0 - MIN_ANGLE_DEG - 0.1)
any_angle = st.floats(min_value=0.0, max_value=180.0)


@PROPERTY_SETTINGS
@given(base_frames(), short_distance, good_distance, good_angle, st.floats(-180.0, 180.0))
def test_p2_too_close(
    frame: BaseFrame, d12: float, d13: float, angle: float, p2_dir: float
) -> None:
    p2 = _point_at(frame, d12, p2_dir)
    p3 = _point_at(frame, d13, angle)
    with pytest.raises(FrameRejected) as exc:
        frame_quality(frame.origin, p2, p3, MIN_DISTANCE_M, MIN_ANGLE_DEG)
    assert exc.value.code == "too_close"
    assert "P2" in exc.value.message


@PROPERTY_SETTINGS
@given(base_frames(), good_distance, short_distance, any_angle)
def test_p3_too_close(frame: BaseFrame, d12: float, d13: float, angle: float) -> None:
    p2 = _point_at(frame, d12, 0.0)
    p3 = _point_at(frame, d13, angle)
    with pytest.raises(FrameRejected) as exc:
        frame_quality(frame.origin, p2, p3, MIN_DISTANCE_M, MIN_ANGLE_DEG)
    assert exc.value.code == "too_close"
    assert "P3" in exc.value.message


@PROPERTY_SETTINGS
@given(
    base_frames(),
    good_distance,
    good_distance,
    st.floats(min_value=0.0, max_value=MIN_ANGLE_DEG - 0.1),
    st.booleans(),
    st.booleans(),
)
def test_nearly_collinear_is_rejected(
    frame: BaseFrame, d12: float, d13: float, off: float, behind: bool, minus_y: bool
) -> None:
    """P3 within min_axis_angle_deg of the X line, in front of P1 or behind it, either side."""
    angle = 180.0 - off if behind else off
    p2 = _point_at(frame, d12, 0.0)
    p3 = _point_at(frame, d13, -angle if minus_y else angle)
    with pytest.raises(FrameRejected) as exc:
        frame_quality(frame.origin, p2, p3, MIN_DISTANCE_M, MIN_ANGLE_DEG)
    assert exc.value.code == "collinear"


def test_degenerate_fixed_cases() -> None:
    p1 = np.array([1.0, 2.0, 3.0])
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    cases = {
        "too_close": [(p1, p1, p1 + ey), (p1, p1 + ex, p1), (p1, p1 + 0.019 * ex, p1 + ey)],
        "collinear": [(p1, p1 + ex, p1 + 2 * ex), (p1, p1 + ex, p1 - ex), (p1, p1 + ex, p1 + ex)],
    }
    for code, triples in cases.items():
        for a, b, c in triples:
            with pytest.raises(FrameRejected) as exc:
                frame_quality(a, b, c, MIN_DISTANCE_M, MIN_ANGLE_DEG)
            assert exc.value.code == code
            assert str(exc.value) == exc.value.message
    q = frame_quality(p1, p1 + 0.5 * ex, p1 + 0.3 * ex + 0.3 * ey, MIN_DISTANCE_M, MIN_ANGLE_DEG)
    assert abs(q.p1_p2_m - 0.5) < TOL
    assert abs(q.p1_p3_m - 0.3 * math.sqrt(2.0)) < TOL
    assert abs(q.angle_deg - 45.0) < TOL


# --- homed pose -----------------------------------------------------------------------------


def spec_pose(
    r_bc: FloatArray,
    p1: FloatArray,
    p0: FloatArray,
    r0: FloatArray,
    p_b: FloatArray,
    q_b_tr: QuatTuple,
) -> tuple[FloatArray, FloatArray]:
    """contract §3 with scipy: p = R_bcᵀ (p_b − P1) − p0, R = R_bcᵀ R_b,tr R0ᵀ."""
    rot_cb = Rotation.from_matrix(r_bc).inv()
    p = np.asarray(rot_cb.apply(p_b - p1), dtype=np.float64) - p0
    r = rot_cb * scipy_rotation(q_b_tr) * Rotation.from_matrix(r0).inv()
    return p, np.asarray(r.as_matrix(), dtype=np.float64)


@PROPERTY_SETTINGS
@given(three_point_sets(), positions(), unit_quaternions(), positions(1.0), rotation_matrices())
def test_homed_pose_matches_spec(
    pts: ThreePoints, p_b: FloatArray, q_b_tr: QuatTuple, p0: FloatArray, r0: FloatArray
) -> None:
    r_bc = frame_from_points(pts.p1, pts.p2, pts.p3)
    p_out, q_out = PoseTransform(r_bc, pts.p1, p0, r0).apply(vec3(p_b), q_b_tr)
    p_exp, r_exp = spec_pose(pts.frame.r_bc, pts.p1, p0, r0, p_b, q_b_tr)
    assert max_abs_diff(p_out, p_exp) < TOL
    assert max_abs_diff(quat_out_matrix(q_out), r_exp) < TOL


@PROPERTY_SETTINGS
@given(base_frames(), positions(), unit_quaternions())
def test_homed_pose_without_zero(frame: BaseFrame, p_b: FloatArray, q_b_tr: QuatTuple) -> None:
    p_out, q_out = PoseTransform(frame.r_bc, frame.origin).apply(vec3(p_b), q_b_tr)
    p_exp, r_exp = spec_pose(frame.r_bc, frame.origin, np.zeros(3), np.eye(3), p_b, q_b_tr)
    assert max_abs_diff(p_out, p_exp) < TOL
    assert max_abs_diff(quat_out_matrix(q_out), r_exp) < TOL


@PROPERTY_SETTINGS
@given(positions(), unit_quaternions(), positions(), rotation_matrices())
def test_zero_before_homing_works_on_the_raw_pose(
    p_b: FloatArray, q_b_tr: QuatTuple, p0: FloatArray, r0: FloatArray
) -> None:
    p_out, q_out = PoseTransform(None, None, p0, r0).apply(vec3(p_b), q_b_tr)
    assert max_abs_diff(p_out, p_b - p0) < TOL
    expected = (scipy_rotation(q_b_tr) * Rotation.from_matrix(r0).inv()).as_matrix()
    assert max_abs_diff(quat_out_matrix(q_out), expected) < TOL


@PROPERTY_SETTINGS
@given(positions(), unit_quaternions())
def test_default_transform_is_identity(p_b: FloatArray, q_b_tr: QuatTuple) -> None:
    p_out, q_out = PoseTransform().apply(vec3(p_b), q_b_tr)
    assert p_out == vec3(p_b)
    assert q_out == q_b_tr


@PROPERTY_SETTINGS
@given(base_frames(), positions(), unit_quaternions(), positions(0.5), unit_quaternions())
def test_zero_at_the_current_pose_reads_zero_and_identity(
    frame: BaseFrame, p_b: FloatArray, q_b_tr: QuatTuple, dp_c: FloatArray, dq: QuatTuple
) -> None:
    """Zero taken at the homed pose (p0, R0): that pose then reads (0, I), and a later pose
    reads its offset in F_c axes (p_c − p0) and its rotation relative to R0."""
    homed = PoseTransform(frame.r_bc, frame.origin)
    p0_t, q0 = homed.apply(vec3(p_b), q_b_tr)
    p0, r0 = np.array(p0_t), quat_out_matrix(q0)
    zeroed = PoseTransform(frame.r_bc, frame.origin, p0, r0)
    p_out, q_out = zeroed.apply(vec3(p_b), q_b_tr)
    assert max_abs_diff(p_out, np.zeros(3)) < TOL
    assert max_abs_diff(quat_out_matrix(q_out), np.eye(3)) < TOL
    # the tracker moves by dp_c (in F_c) and turns by dq (in F_c, applied on the left)
    p_b2 = p_b + frame.r_bc @ dp_c
    rot_c2 = scipy_rotation(dq) * Rotation.from_matrix(r0)
    q_b2_xyzw = (Rotation.from_matrix(frame.r_bc) * rot_c2).as_quat()
    q_b2 = (float(q_b2_xyzw[3]), float(q_b2_xyzw[0]), float(q_b2_xyzw[1]), float(q_b2_xyzw[2]))
    p_out2, q_out2 = zeroed.apply(vec3(p_b2), q_b2)
    assert max_abs_diff(p_out2, dp_c) < TOL
    assert max_abs_diff(quat_out_matrix(q_out2), scipy_rotation(dq).as_matrix()) < TOL
