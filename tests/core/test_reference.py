"""Tests of tracker_homing.core.reference: REF's drift, the base-frame change and its compensation.

A moved base is simulated with a known rigid change built with scipy: every cell point x_b
(and REF, and the tracker) is seen at R_T x_b + t_T afterwards. Expected values come from that
construction and from scipy.spatial.transform, not from the code under test.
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
    base_frames,
    positions,
    quat_matrix,
    rotation_matrices,
    unit_quaternions,
)
from tracker_homing.core.geometry import PoseTransform
from tracker_homing.core.reference import (
    BaseChange,
    ReferencePose,
    RollingPose,
    base_change,
    carry_point,
    compensated_homing,
    drift,
)
from tracker_homing.core.rotations import quat_to_matrix

TOL = 1e-9


def scipy_angle_rad(r: FloatArray) -> float:
    return float(Rotation.from_matrix(r).magnitude())


def vec3(p: FloatArray) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def quat_wxyz(r: FloatArray) -> QuatTuple:
    x, y, z, w = (float(c) for c in Rotation.from_matrix(r).as_quat())
    return (w, x, y, z)


def moved(pose: ReferencePose, rot: Rotation, t: FloatArray) -> ReferencePose:
    """A cell-fixed pose seen from the moved base: (R_T R, R_T p + t_T), via scipy."""
    return ReferencePose(
        position=np.asarray(rot.apply(pose.position), dtype=np.float64) + t,
        rotation=np.asarray(
            (rot * Rotation.from_matrix(pose.rotation)).as_matrix(), dtype=np.float64
        ),
    )


ref_poses = st.builds(ReferencePose, position=positions(), rotation=rotation_matrices())
changes = st.tuples(unit_quaternions(), positions(limit=2.0))


def scipy_change(change: tuple[QuatTuple, FloatArray]) -> tuple[Rotation, FloatArray]:
    q, t = change
    return Rotation.from_matrix(quat_matrix(q)), t


# --- the base change and its compensation -----------------------------------------------------


@PROPERTY_SETTINGS
@given(ref_poses, changes)
def test_base_change_recovers_the_rigid_change(
    stored: ReferencePose, change: tuple[QuatTuple, FloatArray]
) -> None:
    rot, t = scipy_change(change)
    t_change = base_change(stored, moved(stored, rot, t))
    assert float(np.max(np.abs(t_change.rotation - rot.as_matrix()))) < TOL
    assert float(np.max(np.abs(t_change.translation - t))) < TOL


@PROPERTY_SETTINGS
@given(ref_poses, changes, positions())
def test_a_cell_point_is_carried_like_the_reference(
    stored: ReferencePose, change: tuple[QuatTuple, FloatArray], x_b: FloatArray
) -> None:
    rot, t = scipy_change(change)
    t_change = base_change(stored, moved(stored, rot, t))
    expected = np.asarray(rot.apply(x_b), dtype=np.float64) + t
    assert float(np.max(np.abs(carry_point(x_b, t_change) - expected))) < TOL


@PROPERTY_SETTINGS
@given(base_frames(), ref_poses, changes, positions(), unit_quaternions())
def test_compensated_homed_pose_of_the_moved_base_equals_the_unmoved_one(
    frame: BaseFrame,
    stored: ReferencePose,
    change: tuple[QuatTuple, FloatArray],
    p_tracker: FloatArray,
    q_tracker: QuatTuple,
) -> None:
    rot, t = scipy_change(change)
    t_change = base_change(stored, moved(stored, rot, t))
    tracker = ReferencePose(position=p_tracker, rotation=quat_matrix(q_tracker))
    tracker_moved = moved(tracker, rot, t)

    unmoved = PoseTransform(frame.r_bc, frame.origin)
    r_bc_c, p1_c = compensated_homing(frame.r_bc, frame.origin, t_change)
    compensated = PoseTransform(r_bc_c, p1_c)
    p_ref, q_ref = unmoved.apply(vec3(p_tracker), q_tracker)
    p_comp, q_comp = compensated.apply(
        vec3(tracker_moved.position), quat_wxyz(tracker_moved.rotation)
    )

    assert float(np.max(np.abs(np.subtract(p_comp, p_ref)))) < TOL
    r_ref, r_comp = quat_matrix(q_ref), quat_matrix(q_comp)
    assert scipy_angle_rad(r_ref.T @ r_comp) < TOL
    # Independently of PoseTransform: the homed position of the unmoved base.
    assert (
        float(np.max(np.abs(np.subtract(p_ref, frame.r_bc.T @ (p_tracker - frame.origin))))) < TOL
    )
    # Without compensation the moved base's samples are off (unless the change is ~identity).
    p_raw, _ = unmoved.apply(vec3(tracker_moved.position), quat_wxyz(tracker_moved.rotation))
    shift = float(np.linalg.norm(tracker_moved.position - p_tracker))
    assert float(np.linalg.norm(np.subtract(p_raw, p_ref))) == pytest.approx(shift, abs=1e-9)


@PROPERTY_SETTINGS
@given(ref_poses)
def test_identical_poses_give_the_identity_change_and_no_drift(pose: ReferencePose) -> None:
    t_change = base_change(pose, pose)
    assert float(np.max(np.abs(t_change.rotation - np.eye(3)))) < 1e-12
    assert float(np.max(np.abs(t_change.translation))) < 1e-12
    drift_mm, drift_deg = drift(pose, pose)
    assert drift_mm == 0.0
    assert drift_deg < 1e-6


# --- drift ------------------------------------------------------------------------------------


@PROPERTY_SETTINGS
@given(rotation_matrices(), changes)
def test_drift_of_a_reference_at_the_origin_is_the_change_itself(
    r_ref: FloatArray, change: tuple[QuatTuple, FloatArray]
) -> None:
    rot, t = scipy_change(change)
    stored = ReferencePose(position=np.zeros(3), rotation=r_ref)
    drift_mm, drift_deg = drift(stored, moved(stored, rot, t))
    assert drift_mm == pytest.approx(1000.0 * float(np.linalg.norm(t)), abs=1e-9)
    assert drift_deg == pytest.approx(math.degrees(float(rot.magnitude())), abs=1e-7)


@PROPERTY_SETTINGS
@given(ref_poses, changes)
def test_drift_of_a_reference_off_the_origin(
    stored: ReferencePose, change: tuple[QuatTuple, FloatArray]
) -> None:
    """REF at p_s moves by (R_T − I) p_s + t_T; it turns by the angle of R_T whatever p_s."""
    rot, t = scipy_change(change)
    drift_mm, drift_deg = drift(stored, moved(stored, rot, t))
    lever = np.asarray(rot.as_matrix(), dtype=np.float64) - np.eye(3)
    assert drift_mm == pytest.approx(
        1000.0 * float(np.linalg.norm(lever @ stored.position + t)), abs=1e-8
    )
    assert drift_deg == pytest.approx(math.degrees(float(rot.magnitude())), abs=1e-7)


@pytest.mark.parametrize("angle_deg", [0.0, 1e-7, 0.5, 90.0, 179.9999, 180.0])
def test_drift_angle_is_accurate_near_0_and_180_degrees(angle_deg: float) -> None:
    r_s = Rotation.from_euler("zyx", [40.0, -10.0, 70.0], degrees=True)
    turn = Rotation.from_rotvec(math.radians(angle_deg) * np.array([2.0, -1.0, 2.0]) / 3.0)
    stored = ReferencePose(np.zeros(3), np.asarray(r_s.as_matrix(), dtype=np.float64))
    now = ReferencePose(np.zeros(3), np.asarray((turn * r_s).as_matrix(), dtype=np.float64))
    assert drift(stored, now)[1] == pytest.approx(angle_deg, abs=1e-9)


def test_drift_is_blind_to_quaternion_signs() -> None:
    q: QuatTuple = (0.5, -0.5, 0.5, 0.5)
    minus_q: QuatTuple = (-0.5, 0.5, -0.5, -0.5)
    a, b = RollingPose(3), RollingPose(3)
    for sign_flipped in (False, True, False):
        a.add((1.0, 2.0, 3.0), q)
        b.add((1.0, 2.0, 3.0), minus_q if sign_flipped else q)
    mean_a, mean_b = a.mean(), b.mean()
    assert mean_a is not None and mean_b is not None
    assert np.array_equal(mean_a.rotation, mean_b.rotation)
    drift_mm, drift_deg = drift(mean_a, mean_b)
    assert drift_mm == 0.0
    assert drift_deg < 1e-6
    assert float(np.max(np.abs(mean_a.rotation - quat_matrix(q)))) < 1e-12


# --- the rolling mean -------------------------------------------------------------------------


def fresh_mean(positions_: FloatArray, quats_wxyz: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Mean position and scipy's chordal L2 mean rotation of a window."""
    rot = Rotation.from_quat(quats_wxyz[:, [1, 2, 3, 0]]).mean()
    return positions_.mean(axis=0), np.asarray(rot.as_matrix(), dtype=np.float64)


def test_rolling_mean_of_a_partial_and_a_full_window() -> None:
    rng = np.random.default_rng(5)
    rolling = RollingPose(8)
    assert rolling.mean() is None
    assert (rolling.count, rolling.capacity) == (0, 8)
    quats = np.asarray((Rotation.from_rotvec(rng.normal(scale=0.2, size=(20, 3)))).as_quat())[
        :, [3, 0, 1, 2]
    ]
    pos = rng.uniform(-3.0, 3.0, size=(20, 3))
    for i in range(20):
        rolling.add(vec3(pos[i]), (quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]))
        last = slice(max(0, i - 7), i + 1)
        p_exp, r_exp = fresh_mean(pos[last], quats[last])
        mean = rolling.mean()
        assert mean is not None
        assert rolling.count == min(i + 1, 8)
        assert float(np.max(np.abs(mean.position - p_exp))) < 1e-12
        assert float(np.max(np.abs(mean.rotation - r_exp))) < 1e-12


def test_rolling_mean_clear_and_capacity() -> None:
    rolling = RollingPose(1)
    rolling.add((1.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    rolling.add((2.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0))
    mean = rolling.mean()
    assert mean is not None and rolling.count == 1
    assert mean.position.tolist() == [2.0, 0.0, 0.0]
    assert np.allclose(mean.rotation, quat_to_matrix((0.0, 1.0, 0.0, 0.0)), atol=1e-15)
    rolling.clear()
    assert rolling.count == 0 and rolling.mean() is None
    with pytest.raises(ValueError, match="at least 1"):
        RollingPose(0)


def test_rolling_mean_stays_exact_over_a_million_samples() -> None:
    """Slowly wandering poses with jumps (bumps) up to 100 m away: no drift of the running sums.

    The capacity is prime, so the ring's wrap and the exact re-summation fall at ever other
    points of the chunks.
    """
    capacity = 997
    rng = np.random.default_rng(capacity)
    rolling = RollingPose(capacity)
    chunk = 100_000
    for _ in range(10):
        centre_p = rng.uniform(-100.0, 100.0, size=3)
        centre_r = Rotation.random(random_state=rng)
        pos = centre_p + np.cumsum(rng.normal(scale=1e-3, size=(chunk, 3)), axis=0)
        turns = Rotation.from_rotvec(rng.normal(scale=0.02, size=(chunk, 3)))
        quats = np.asarray((centre_r * turns).as_quat())[:, [3, 0, 1, 2]]
        quats[rng.random(chunk) < 0.5] *= -1.0
        for p, q in zip(pos.tolist(), quats.tolist(), strict=True):
            rolling.add((p[0], p[1], p[2]), (q[0], q[1], q[2], q[3]))
        p_exp, r_exp = fresh_mean(pos[-capacity:], quats[-capacity:])
        mean = rolling.mean()
        assert mean is not None
        assert float(np.max(np.abs(mean.position - p_exp))) < 1e-9
        assert scipy_angle_rad(r_exp.T @ mean.rotation) < 1e-9


def test_base_change_of_rolling_means_undoes_a_bump() -> None:
    """REF's averaged pose before and after a known bump gives the bump, noise-free."""
    bump = BaseChange(
        rotation=np.asarray(
            Rotation.from_euler("z", 2.0, degrees=True).as_matrix(), dtype=np.float64
        ),
        translation=np.array([0.02, 0.0, 0.0]),
    )
    before, after = RollingPose(4), RollingPose(4)
    r_ref = np.asarray(Rotation.from_euler("zyx", [50.0, 20.0, -30.0], degrees=True).as_matrix())
    q_ref = quat_wxyz(r_ref)
    p_ref = np.array([0.8, 0.1, 0.0])
    for _ in range(4):
        before.add(vec3(p_ref), q_ref)
        after.add(vec3(bump.rotation @ p_ref + bump.translation), quat_wxyz(bump.rotation @ r_ref))
    stored, now = before.mean(), after.mean()
    assert stored is not None and now is not None
    found = base_change(stored, now)
    assert np.allclose(found.rotation, bump.rotation, atol=1e-12)
    assert np.allclose(found.translation, bump.translation, atol=1e-12)
    drift_mm, drift_deg = drift(stored, now)
    assert drift_deg == pytest.approx(2.0, abs=1e-9)
    # REF 0.8 m from the turn axis moves by the 20 mm push plus its swing about the origin.
    swing = np.asarray(Rotation.from_euler("z", 2.0, degrees=True).apply(p_ref)) - p_ref
    assert drift_mm == pytest.approx(
        1000.0 * float(np.linalg.norm(swing + np.array([0.02, 0.0, 0.0]))), abs=1e-9
    )


def test_rolling_mean_forgets_the_rounding_of_a_glitch() -> None:
    """A burst of far-off positions (1e8 m, still accepted as raw samples) leaves the window;
    within one more window the mean is exact again, where plain running sums stay off by
    ~eps·capacity·1e8 ≈ 1e-8 m for ever."""
    capacity = 50
    rng = np.random.default_rng(7)
    rolling = RollingPose(capacity)
    identity: QuatTuple = (1.0, 0.0, 0.0, 0.0)
    glitch = rng.uniform(-1e8, 1e8, size=(capacity, 3))
    normal = rng.uniform(-1.0, 1.0, size=(3 * capacity, 3))
    for p in np.concatenate((glitch, normal)):
        rolling.add(vec3(p), identity)
    mean = rolling.mean()
    assert mean is not None
    assert float(np.max(np.abs(mean.position - normal[-capacity:].mean(axis=0)))) < 1e-12
