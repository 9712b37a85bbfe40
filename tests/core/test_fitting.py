"""Tests of tracker_homing.core.fitting: the frame fitted to N points of known position.

References are independent of the code: known frames (scipy's random rotations), the
three-point construction of contract §3, and scipy's ``Rotation.align_vectors`` as the
reference rigid fit; the uncertainty is checked against Monte Carlo fits with known noise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracker_homing.contract.payloads import FitQuality
from tracker_homing.core.fitting import (
    FitRejected,
    check_spread,
    fit_covariance,
    fit_frame,
    fit_quality,
)
from tracker_homing.core.geometry import frame_from_points

FloatArray = np.ndarray

#: Six known points of a cell [m, F_c]: the three-point method's three, and three more.
CELL_POINTS_C = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.8, 0.0, 0.0],
        [0.3, 0.6, 0.0],
        [0.8, 0.6, 0.0],
        [0.0, 0.6, 0.0],
        [0.4, 0.3, 0.4],
    ]
)


def known_frame(seed: int) -> tuple[FloatArray, FloatArray]:
    """A random frame: R_bc and O_c in F_b [m]."""
    rng = np.random.default_rng(seed)
    r_bc = Rotation.random(random_state=rng).as_matrix()
    origin = rng.uniform(-2.0, 2.0, 3)
    return r_bc, origin


def measured(r_bc: FloatArray, origin: FloatArray, at_c: FloatArray) -> FloatArray:
    """Where the known points are in F_b, exactly."""
    points: FloatArray = at_c @ r_bc.T + origin
    return points


def reference_fit(at_c: FloatArray, measured_b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """scipy's rigid fit: the rotation aligning the centred points, and the origin."""
    centre_c, centre_b = at_c.mean(axis=0), measured_b.mean(axis=0)
    rotation, _ = Rotation.align_vectors(measured_b - centre_b, at_c - centre_c)
    r_bc = rotation.as_matrix()
    return r_bc, centre_b - r_bc @ centre_c


def judged(at_c: FloatArray, measured_b: FloatArray) -> FitQuality:
    """The quality of the fit with the default limits (outliers over 2 mm)."""
    fit = fit_frame(at_c, measured_b)
    return fit_quality(at_c, measured_b, fit.residuals_mm, 2.0, 0.02, 5.0)


def angle_deg(a: FloatArray, b: FloatArray) -> float:
    return float(np.degrees(Rotation.from_matrix(a.T @ b).magnitude()))


@pytest.mark.parametrize("seed", range(20))
def test_three_points_on_the_axes_give_the_three_point_frame(seed: int) -> None:
    r_bc, origin = known_frame(seed)
    rng = np.random.default_rng(100 + seed)
    a, b, c = rng.uniform(0.1, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(0.1, 1.5)
    at_c = np.array([[0.0, 0.0, 0.0], [a, 0.0, 0.0], [b, c, 0.0]])
    p1, p2, p3 = measured(r_bc, origin, at_c)
    fit = fit_frame(at_c, np.array([p1, p2, p3]))
    np.testing.assert_allclose(fit.r_bc, frame_from_points(p1, p2, p3), rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(fit.origin, p1, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(fit.residuals_mm, 0.0, atol=1e-9)


@pytest.mark.parametrize("seed", range(20))
def test_residuals_equal_those_of_scipys_fit(seed: int) -> None:
    r_bc, origin = known_frame(seed)
    rng = np.random.default_rng(200 + seed)
    n = int(rng.integers(3, 33))
    at_c = rng.uniform(-1.0, 1.0, (n, 3))
    measured_b = measured(r_bc, origin, at_c) + rng.normal(0.0, 0.002, (n, 3))
    fit = fit_frame(at_c, measured_b)
    ref_r, ref_o = reference_fit(at_c, measured_b)
    expected_mm = np.linalg.norm(at_c @ ref_r.T + ref_o - measured_b, axis=1) * 1000.0
    np.testing.assert_allclose(fit.residuals_mm, expected_mm, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(fit.r_bc, ref_r, rtol=0.0, atol=1e-9)
    assert np.linalg.det(fit.r_bc) == pytest.approx(1.0, abs=1e-12)


def test_a_mirrored_set_still_gives_a_proper_rotation() -> None:
    """Measured points that are a reflection of the known ones: the best proper rotation."""
    at_c = CELL_POINTS_C
    mirrored = at_c * np.array([1.0, 1.0, -1.0])
    fit = fit_frame(at_c, mirrored)
    assert np.linalg.det(fit.r_bc) == pytest.approx(1.0, abs=1e-12)
    ref_r, ref_o = reference_fit(at_c, mirrored)
    expected_mm = np.linalg.norm(at_c @ ref_r.T + ref_o - mirrored, axis=1) * 1000.0
    np.testing.assert_allclose(fit.residuals_mm, expected_mm, rtol=0.0, atol=1e-9)


def test_six_noisy_points_beat_three_over_500_trials() -> None:
    """Monte Carlo: same noise per point; error of the frame at the cell's corners [mm]."""
    rng = np.random.default_rng(7)
    sigma_m = 0.001
    corners_c = np.array([[x, y, z] for x in (0.0, 0.8) for y in (0.0, 0.6) for z in (0.0, 0.4)])
    three_errors, fit_errors, three_angles, fit_angles = [], [], [], []
    for trial in range(500):
        r_bc, origin = known_frame(1000 + trial)
        truth_b = measured(r_bc, origin, corners_c)
        noisy = measured(r_bc, origin, CELL_POINTS_C) + rng.normal(0.0, sigma_m, (6, 3))
        p1, p2, p3 = noisy[:3]
        r3 = frame_from_points(p1, p2, p3)
        three_b = corners_c @ r3.T + p1
        fit = fit_frame(CELL_POINTS_C, noisy)
        fit_b = corners_c @ fit.r_bc.T + fit.origin
        three_errors.append(np.linalg.norm(three_b - truth_b, axis=1).mean() * 1000.0)
        fit_errors.append(np.linalg.norm(fit_b - truth_b, axis=1).mean() * 1000.0)
        three_angles.append(angle_deg(r3, r_bc))
        fit_angles.append(angle_deg(fit.r_bc, r_bc))
    assert np.mean(fit_errors) < np.mean(three_errors)
    assert np.mean(fit_angles) < np.mean(three_angles)
    assert np.mean(np.array(fit_errors) < np.array(three_errors)) > 0.5


def test_a_point_moved_by_10_mm_is_the_outlier() -> None:
    r_bc, origin = known_frame(3)
    rng = np.random.default_rng(4)
    measured_b = measured(r_bc, origin, CELL_POINTS_C) + rng.normal(0.0, 0.0002, (6, 3))
    direction = rng.normal(size=3)
    measured_b[3] += 0.010 * direction / np.linalg.norm(direction)
    quality = judged(CELL_POINTS_C, measured_b)
    assert quality.outliers == [4]
    assert quality.worst_point == 4
    assert sum(r > 2.0 for r in quality.residuals_mm) > 1  # the plain threshold flags more
    expected_rms = math.sqrt(sum(r * r for r in quality.residuals_mm) / 6)
    assert quality.rms_mm == pytest.approx(expected_rms, rel=1e-12)
    without = np.delete(measured_b, 3, axis=0)
    clean = judged(np.delete(CELL_POINTS_C, 3, axis=0), without)
    assert clean.outliers == []


def test_uncertainty_matches_monte_carlo() -> None:
    """The first-order covariance of the fit against the scatter of 4000 noisy fits."""
    r_bc, origin = known_frame(11)
    rng = np.random.default_rng(12)
    sigmas = np.array([0.0005, 0.001, 0.0015, 0.0005, 0.002, 0.001])
    exact = measured(r_bc, origin, CELL_POINTS_C)
    errors = []
    for _ in range(4000):
        noisy = exact + rng.normal(size=(6, 3)) * sigmas[:, None]
        fit = fit_frame(CELL_POINTS_C, noisy)
        d_origin = r_bc.T @ (fit.origin - origin)
        d_phi = Rotation.from_matrix(r_bc.T @ fit.r_bc).as_rotvec()
        errors.append(np.concatenate((d_origin, d_phi)))
    empirical = np.cov(np.array(errors).T)
    predicted = fit_covariance(CELL_POINTS_C, r_bc, [np.eye(3) * s * s for s in sigmas])
    np.testing.assert_allclose(np.diag(predicted), np.diag(empirical), rtol=0.1)


@pytest.mark.parametrize(
    ("points", "code"),
    [
        ([[0, 0, 0], [1, 0, 0]], "too_few_points"),
        ([[0, 0, 0]] * 33, "too_many_points"),
        ([[0, 0, 0], [0.001, 0, 0], [0, 0.001, 0]], "too_close"),
        ([[0, 0, 0], [1, 0, 0], [2, 0.01, 0]], "collinear"),
    ],
)
def test_points_that_fix_no_frame_are_refused(points: list[list[float]], code: str) -> None:
    with pytest.raises(FitRejected) as refused:
        check_spread(np.array(points, dtype=float), 0.02, 5.0)
    assert refused.value.code == code


def test_a_well_spread_set_passes() -> None:
    check_spread(CELL_POINTS_C, 0.02, 5.0)
