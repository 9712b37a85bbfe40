"""Property tests of tracker_homing.core.rotations against scipy.spatial.transform (contract §3).

Quaternions are compared as matrices, or up to sign, since q and −q are the same rotation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.strategies import (
    PROPERTY_SETTINGS,
    FloatArray,
    QuatTuple,
    positions,
    quat_matrix,
    rotation_matrices,
    rotation_windows,
    scipy_rotation,
    uniform_rotation_windows,
    unit_quaternions,
)
from tracker_homing.core.rotations import (
    IDENTITY_MAT,
    IDENTITY_QUAT,
    Mat3,
    angles_to_deg,
    chordal_mean,
    matrix_to_quat,
    matrix_to_zyx_deg,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    rms_angle_deg,
    rms_distance,
    rotation_error,
    zyx_deg_to_matrix,
)

TOL = 1e-9


def as_array(m: object) -> FloatArray:
    """A Mat3 tuple (or anything array-like) as a float (3, 3) array."""
    return np.asarray(m, dtype=np.float64)


def as_tuple3(r: FloatArray) -> Mat3:
    """A (3, 3) array as the Mat3 tuple the per-sample functions take."""
    r0, r1, r2 = ((float(row[0]), float(row[1]), float(row[2])) for row in r)
    return (r0, r1, r2)


def max_abs_diff(a: object, b: object) -> float:
    return float(np.max(np.abs(as_array(a) - as_array(b))))


def to_scipy_order(q: QuatTuple) -> FloatArray:
    """(w, x, y, z) -> scipy's (x, y, z, w)."""
    return np.array([q[1], q[2], q[3], q[0]], dtype=np.float64)


def same_up_to_sign(a: QuatTuple, b: FloatArray) -> float:
    """Smallest component-wise distance between quaternion a and ±b."""
    va = np.asarray(a, dtype=np.float64)
    return float(min(np.max(np.abs(va - b)), np.max(np.abs(va + b))))


def wrap_deg(d: float) -> float:
    """Angle difference [deg] wrapped to [-180, 180)."""
    return (d + 180.0) % 360.0 - 180.0


def check_zyx_ranges(gamma: float, beta: float, alpha: float) -> None:
    assert -90.0 <= beta <= 90.0
    assert -180.0 < gamma <= 180.0
    assert -180.0 < alpha <= 180.0


def ref_rel_angles_deg(rotations: FloatArray, reference: FloatArray) -> FloatArray:
    """scipy: magnitude [deg] of reference⁻¹ · R_n for each rotation."""
    rel = Rotation.from_matrix(reference).inv() * Rotation.from_matrix(rotations)
    return np.asarray(np.degrees(rel.magnitude()), dtype=np.float64)


def markley_mean(quats: list[QuatTuple]) -> FloatArray:
    """Markley et al. 2007: eigenvector of the largest eigenvalue of Σ q qᵀ, as a matrix.

    Only meaningful when that eigenvalue is simple; callers check :func:`markley_gap`.
    """
    q = np.asarray(quats, dtype=np.float64)
    _vals, vecs = np.linalg.eigh(q.T @ q)
    w, x, y, z = (float(c) for c in vecs[:, -1])
    return quat_matrix((w, x, y, z))


def markley_gap(quats: list[QuatTuple]) -> float:
    """Gap between the two largest eigenvalues of Σ q qᵀ, per sample (0 = mean undefined)."""
    q = np.asarray(quats, dtype=np.float64)
    vals = np.linalg.eigvalsh(q.T @ q)
    return float(vals[-1] - vals[-2]) / len(quats)


def quats_of(matrices: FloatArray) -> list[QuatTuple]:
    """(w, x, y, z) quaternions of (N, 3, 3) matrices, via scipy."""
    xyzw = np.asarray(Rotation.from_matrix(matrices).as_quat(), dtype=np.float64)
    return [(float(q[3]), float(q[0]), float(q[1]), float(q[2])) for q in xyzw]


# --- quaternions and matrices -------------------------------------------------------------


@PROPERTY_SETTINGS
@given(unit_quaternions())
def test_quat_to_matrix_matches_scipy(q: QuatTuple) -> None:
    ref = Rotation.from_quat(to_scipy_order(q)).as_matrix()
    assert max_abs_diff(quat_to_matrix(q), ref) < TOL


@PROPERTY_SETTINGS
@given(unit_quaternions())
def test_quat_and_its_negative_give_the_same_matrix(q: QuatTuple) -> None:
    neg = (-q[0], -q[1], -q[2], -q[3])
    assert max_abs_diff(quat_to_matrix(q), quat_to_matrix(neg)) == 0.0


@PROPERTY_SETTINGS
@given(rotation_matrices())
def test_matrix_to_quat_matches_scipy_with_w_nonnegative(r: FloatArray) -> None:
    q = matrix_to_quat(r)
    assert q[0] >= 0.0
    assert abs(math.sqrt(sum(c * c for c in q)) - 1.0) < TOL
    ref = np.asarray(Rotation.from_matrix(r).as_quat(), dtype=np.float64)  # x, y, z, w
    ref_wxyz = np.array([ref[3], ref[0], ref[1], ref[2]])
    assert same_up_to_sign(q, ref_wxyz) < TOL
    # and it is the same rotation
    assert max_abs_diff(quat_matrix(q), r) < TOL


@PROPERTY_SETTINGS
@given(rotation_matrices())
def test_matrix_to_quat_accepts_tuples(r: FloatArray) -> None:
    assert matrix_to_quat(as_tuple3(r)) == matrix_to_quat(r)


@PROPERTY_SETTINGS
@given(unit_quaternions())
def test_quat_matrix_round_trip(q: QuatTuple) -> None:
    back = matrix_to_quat(quat_to_matrix(q))
    assert back[0] >= 0.0
    assert same_up_to_sign(back, np.asarray(q)) < TOL


@PROPERTY_SETTINGS
@given(
    unit_quaternions(),
    st.floats(min_value=1e-3, max_value=1e3),
    st.sampled_from([-1.0, 1.0]),
)
def test_quat_normalize_is_unit_with_w_nonnegative(q: QuatTuple, scale: float, sign: float) -> None:
    scaled = (sign * scale * q[0], sign * scale * q[1], sign * scale * q[2], sign * scale * q[3])
    n = quat_normalize(scaled)
    assert n[0] >= 0.0
    assert abs(math.sqrt(sum(c * c for c in n)) - 1.0) < TOL
    assert same_up_to_sign(n, np.asarray(q)) < TOL


@PROPERTY_SETTINGS
@given(unit_quaternions(), unit_quaternions())
def test_quat_multiply_composes_like_scipy(a: QuatTuple, b: QuatTuple) -> None:
    """a ⊗ b applies b first, then a: matrix R_a R_b."""
    ref = (scipy_rotation(a) * scipy_rotation(b)).as_matrix()
    assert max_abs_diff(quat_matrix(quat_multiply(a, b)), ref) < TOL
    assert max_abs_diff(quat_matrix(quat_multiply(a, b)), quat_matrix(a) @ quat_matrix(b)) < TOL


@PROPERTY_SETTINGS
@given(unit_quaternions())
def test_quat_conjugate_is_inverse(q: QuatTuple) -> None:
    ref = scipy_rotation(q).inv().as_matrix()
    assert max_abs_diff(quat_matrix(quat_conjugate(q)), ref) < TOL
    ident = quat_multiply(q, quat_conjugate(q))
    assert same_up_to_sign(ident, np.asarray(IDENTITY_QUAT)) < TOL


def test_identity_constants() -> None:
    assert quat_to_matrix(IDENTITY_QUAT) == IDENTITY_MAT
    assert matrix_to_quat(IDENTITY_MAT) == IDENTITY_QUAT
    assert matrix_to_zyx_deg(IDENTITY_MAT) == (0.0, 0.0, 0.0)


@PROPERTY_SETTINGS
@given(rotation_matrices(), st.floats(min_value=1e-6, max_value=1e-2))
def test_rotation_error(r: FloatArray, eps: float) -> None:
    assert rotation_error(r) < 1e-12
    assert rotation_error(r * (1.0 + eps)) > eps
    assert rotation_error(-r) >= 2.0 - 1e-12  # a reflection: det = -1


# --- Euler angles ---------------------------------------------------------------------------


def scipy_zyx_matrix(gamma: float, beta: float, alpha: float) -> FloatArray:
    """Rz(gamma) Ry(beta) Rx(alpha), degrees, from scipy's intrinsic 'ZYX'."""
    rot = Rotation.from_euler("ZYX", [gamma, beta, alpha], degrees=True)
    return np.asarray(rot.as_matrix(), dtype=np.float64)


angles_180 = st.floats(min_value=-180.0, max_value=180.0)


@PROPERTY_SETTINGS
@given(rotation_matrices())
def test_zyx_angles_rebuild_the_matrix(r: FloatArray) -> None:
    gamma, beta, alpha = matrix_to_zyx_deg(as_tuple3(r))
    check_zyx_ranges(gamma, beta, alpha)
    assert max_abs_diff(scipy_zyx_matrix(gamma, beta, alpha), r) < TOL


@PROPERTY_SETTINGS
@given(angles_180, st.floats(min_value=-90.0, max_value=90.0), angles_180)
def test_zyx_deg_to_matrix_matches_scipy(gamma: float, beta: float, alpha: float) -> None:
    assert (
        max_abs_diff(zyx_deg_to_matrix(gamma, beta, alpha), scipy_zyx_matrix(gamma, beta, alpha))
        < TOL
    )


@PROPERTY_SETTINGS
@given(angles_180, st.floats(min_value=-89.0, max_value=89.0), angles_180)
def test_zyx_angles_round_trip_away_from_gimbal_lock(
    gamma: float, beta: float, alpha: float
) -> None:
    g, b, a = matrix_to_zyx_deg(as_tuple3(scipy_zyx_matrix(gamma, beta, alpha)))
    check_zyx_ranges(g, b, a)
    assert abs(wrap_deg(g - gamma)) < TOL
    assert abs(b - beta) < TOL
    assert abs(wrap_deg(a - alpha)) < TOL


def exact_gimbal_matrix(gamma: float, sign: float, alpha: float) -> FloatArray:
    """Rz(gamma) Ry(sign·90) Rx(alpha) with Ry exact, so r00 = r10 = 0 and r20 = −sign."""
    cg, sg = math.cos(math.radians(gamma)), math.sin(math.radians(gamma))
    ca, sa = math.cos(math.radians(alpha)), math.sin(math.radians(alpha))
    rz = np.array([[cg, -sg, 0.0], [sg, cg, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[0.0, 0.0, sign], [0.0, 1.0, 0.0], [-sign, 0.0, 0.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    return np.asarray(rz @ ry @ rx, dtype=np.float64)


@PROPERTY_SETTINGS
@given(angles_180, st.sampled_from([-1.0, 1.0]), angles_180)
def test_zyx_at_exact_gimbal_lock(gamma: float, sign: float, alpha: float) -> None:
    r = exact_gimbal_matrix(gamma, sign, alpha)
    assert r[0, 0] == 0.0 and r[1, 0] == 0.0 and r[2, 0] == -sign
    g, b, a = matrix_to_zyx_deg(as_tuple3(r))
    check_zyx_ranges(g, b, a)
    assert b == sign * 90.0
    assert a == 0.0
    assert max_abs_diff(scipy_zyx_matrix(g, b, a), r) < TOL
    # only gamma ∓ alpha is defined at gimbal lock (gamma − alpha at +90, gamma + alpha at −90)
    assert abs(wrap_deg(g - (gamma - sign * alpha))) < 1e-9


@PROPERTY_SETTINGS
@given(angles_180, st.sampled_from([-1.0, 1.0]), angles_180)
def test_zyx_at_gimbal_lock_from_euler_angles(gamma: float, sign: float, alpha: float) -> None:
    """beta = ±90 through the usual formulas (cos(90°) is 6e-17, not 0) is also at gimbal lock."""
    for r in (
        scipy_zyx_matrix(gamma, sign * 90.0, alpha),
        zyx_deg_to_matrix(gamma, sign * 90.0, alpha),
    ):
        g, b, a = matrix_to_zyx_deg(as_tuple3(as_array(r)))
        check_zyx_ranges(g, b, a)
        assert abs(b - sign * 90.0) < TOL
        assert a == 0.0
        assert max_abs_diff(scipy_zyx_matrix(g, b, a), r) < TOL


@PROPERTY_SETTINGS
@given(
    angles_180,
    st.sampled_from([-1.0, 1.0]),
    st.floats(min_value=-12.0, max_value=0.0),
    angles_180,
)
def test_zyx_near_gimbal_lock_round_trips_the_matrix(
    gamma: float, sign: float, log10_eps: float, alpha: float
) -> None:
    """beta = ±(90 − eps) for eps from 1e-12 to 1 degree."""
    beta = sign * (90.0 - 10.0**log10_eps)
    r = scipy_zyx_matrix(gamma, beta, alpha)
    g, b, a = matrix_to_zyx_deg(as_tuple3(r))
    check_zyx_ranges(g, b, a)
    assert abs(b - beta) < TOL
    assert max_abs_diff(scipy_zyx_matrix(g, b, a), r) < TOL
    assert max_abs_diff(zyx_deg_to_matrix(g, b, a), r) < TOL


@pytest.mark.parametrize("eps", [10.0**-k for k in range(13)])
@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_zyx_near_gimbal_lock_fixed_eps(eps: float, sign: float) -> None:
    for gamma, alpha in ((30.0, -50.0), (-179.0, 179.0), (180.0, 180.0), (0.0, 90.0)):
        beta = sign * (90.0 - eps)
        r = scipy_zyx_matrix(gamma, beta, alpha)
        g, b, a = matrix_to_zyx_deg(as_tuple3(r))
        check_zyx_ranges(g, b, a)
        assert max_abs_diff(scipy_zyx_matrix(g, b, a), r) < TOL


def test_zyx_half_open_range_at_180() -> None:
    """A half turn about Z or X reads +180, never −180."""
    g, b, a = matrix_to_zyx_deg(((-1.0, 0.0, 0.0), (-0.0, -1.0, 0.0), (0.0, 0.0, 1.0)))
    assert (g, b, a) == (180.0, 0.0, 0.0)
    g, b, a = matrix_to_zyx_deg(((1.0, 0.0, 0.0), (0.0, -1.0, -0.0), (0.0, -0.0, -1.0)))
    assert (g, b) == (0.0, 0.0) and a == 180.0


# --- chordal mean ---------------------------------------------------------------------------


def assert_rotation(r: FloatArray) -> None:
    assert r.shape == (3, 3)
    assert abs(float(np.linalg.det(r)) - 1.0) < TOL
    assert float(np.max(np.abs(r.T @ r - np.eye(3)))) < TOL


@PROPERTY_SETTINGS
@given(rotation_windows(), st.data())
def test_chordal_mean_blind_to_quaternion_signs(
    window: tuple[FloatArray, list[QuatTuple]], data: st.DataObject
) -> None:
    """A window whose quaternions have half their signs flipped averages to the same rotation."""
    _matrices, quats = window
    flips = data.draw(st.permutations([i % 2 == 0 for i in range(len(quats))]))
    flipped = [(-q[0], -q[1], -q[2], -q[3]) if f else q for q, f in zip(quats, flips, strict=True)]
    plain = chordal_mean(np.stack([as_array(quat_to_matrix(q)) for q in quats]))
    mixed = chordal_mean(np.stack([as_array(quat_to_matrix(q)) for q in flipped]))
    assert max_abs_diff(plain, mixed) < TOL
    assert_rotation(mixed)


def test_flipped_window_defeats_naive_averaging() -> None:
    """The flipped-sign window is a real trap: naive component-wise quaternion averaging fails it,
    the chordal mean does not."""
    half = math.radians(10.0) / 2
    quats: list[QuatTuple] = [(math.cos(half), 0.0, 0.0, math.sin(half))] * 4
    flipped = [q if i % 2 else (-q[0], -q[1], -q[2], -q[3]) for i, q in enumerate(quats)]
    naive = np.mean(np.asarray(flipped), axis=0)
    assert float(np.linalg.norm(naive)) < 1e-12  # the naive average is not even a rotation
    mean = chordal_mean(np.stack([as_array(quat_to_matrix(q)) for q in flipped]))
    assert max_abs_diff(mean, quat_to_matrix(quats[0])) < TOL


@PROPERTY_SETTINGS
@given(rotation_windows())
def test_chordal_mean_matches_markley_and_scipy(window: tuple[FloatArray, list[QuatTuple]]) -> None:
    matrices, quats = window
    assume(markley_gap(quats) > 1e-3)
    mean = chordal_mean(matrices)
    assert_rotation(mean)
    assert max_abs_diff(mean, markley_mean(quats)) < TOL
    assert max_abs_diff(mean, Rotation.from_matrix(matrices).mean().as_matrix()) < TOL


@PROPERTY_SETTINGS
@given(uniform_rotation_windows())
def test_chordal_mean_of_unrelated_rotations(matrices: FloatArray) -> None:
    """Widely spread windows (including sums with det < 0, where the SVD needs its sign fix)."""
    mean = chordal_mean(matrices)
    assert_rotation(mean)
    quats = quats_of(matrices)
    assume(markley_gap(quats) > 1e-3)
    assert max_abs_diff(mean, markley_mean(quats)) < 1e-8
    assert max_abs_diff(mean, Rotation.from_matrix(matrices).mean().as_matrix()) < 1e-8


def test_chordal_mean_with_negative_determinant_sum() -> None:
    """Turns of 180° about X, 150° about Y, 120° about Z: the summed matrix has det < 0, so the
    plain SVD projection U Vᵀ would be a reflection; the mean is still well defined."""
    rots = Rotation.from_rotvec(
        np.radians([[180.0, 0.0, 0.0], [0.0, 150.0, 0.0], [0.0, 0.0, 120.0]])
    )
    matrices = np.asarray(rots.as_matrix(), dtype=np.float64)
    assert float(np.linalg.det(matrices.sum(axis=0))) < 0.0
    mean = chordal_mean(matrices)
    assert_rotation(mean)
    quats = quats_of(matrices)
    assert markley_gap(quats) > 1e-3
    assert max_abs_diff(mean, markley_mean(quats)) < TOL
    assert max_abs_diff(mean, rots.mean().as_matrix()) < TOL


@PROPERTY_SETTINGS
@given(rotation_matrices(), st.integers(min_value=1, max_value=50))
def test_chordal_mean_of_identical_rotations(r: FloatArray, n: int) -> None:
    mean = chordal_mean(np.stack([r] * n))
    assert_rotation(mean)
    assert max_abs_diff(mean, r) < TOL


# --- spreads --------------------------------------------------------------------------------


@PROPERTY_SETTINGS
@given(uniform_rotation_windows(min_size=1, max_size=20), rotation_matrices())
def test_angles_to_deg_match_scipy_magnitude(matrices: FloatArray, reference: FloatArray) -> None:
    angles = angles_to_deg(matrices, reference)
    assert angles.shape == (len(matrices),)
    assert float(np.max(np.abs(angles - ref_rel_angles_deg(matrices, reference)))) < TOL
    assert float(np.min(angles)) >= 0.0 and float(np.max(angles)) <= 180.0


@PROPERTY_SETTINGS
@given(rotation_windows(max_spread_deg=5.0), rotation_matrices())
def test_rms_angle_deg_matches_scipy(
    window: tuple[FloatArray, list[QuatTuple]], reference: FloatArray
) -> None:
    matrices, _quats = window
    expected = math.sqrt(float(np.mean(ref_rel_angles_deg(matrices, reference) ** 2)))
    assert abs(rms_angle_deg(matrices, reference) - expected) < TOL
    mean = chordal_mean(matrices)
    expected_spread = math.sqrt(float(np.mean(ref_rel_angles_deg(matrices, mean) ** 2)))
    assert abs(rms_angle_deg(matrices, mean) - expected_spread) < TOL


@PROPERTY_SETTINGS
@given(st.floats(min_value=0.0, max_value=180.0), rotation_matrices(), st.sampled_from("xyz"))
def test_angles_to_deg_known_angle(angle: float, reference: FloatArray, axis: str) -> None:
    r = reference @ Rotation.from_euler(axis, angle, degrees=True).as_matrix()
    assert abs(float(angles_to_deg(r[np.newaxis], reference)[0]) - angle) < TOL


@PROPERTY_SETTINGS
@given(st.lists(positions(), min_size=1, max_size=30), positions())
def test_rms_distance_direct(points: list[FloatArray], reference: FloatArray) -> None:
    ref = [float(c) for c in reference]
    expected = math.sqrt(
        sum(math.dist([float(c) for c in p], ref) ** 2 for p in points) / len(points)
    )
    assert abs(rms_distance(np.stack(points), reference) - expected) < TOL
