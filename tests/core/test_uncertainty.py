"""Tests of tracker_homing.core.uncertainty: the 1σ uncertainty of a taught frame.

The analytic Jacobian is checked against central finite differences of
``frame_from_points`` (rotation error via scipy's rotation vector); the reported
figures against per-direction sums over a dense sphere of directions; and the whole
chain against Monte Carlo homings with known Gaussian noise (the honest check of issue 13).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.strategies import PROPERTY_SETTINGS, FloatArray, ThreePoints, three_point_sets
from tracker_homing.contract.payloads import FrameUncertainty
from tracker_homing.core.geometry import frame_from_points
from tracker_homing.core.uncertainty import (
    frame_covariance,
    frame_jacobian,
    frame_uncertainty,
    isotropic_covariance,
    mean_covariance,
    uncertainty_figures,
)

FD_STEP_M = 1e-6


def frame_error(p1_0: FloatArray, r0: FloatArray, points: FloatArray) -> FloatArray:
    """(δo, δφ) in F_c of the frame taught from ``points`` (9,) against the frame (p1_0, r0)."""
    p1, p2, p3 = points[:3], points[3:6], points[6:]
    r = frame_from_points(p1, p2, p3)
    rotvec = Rotation.from_matrix(r0.T @ r).as_rotvec()
    return np.concatenate((r0.T @ (p1 - p1_0), rotvec))


def fibonacci_sphere(n: int) -> FloatArray:
    """n unit vectors (n, 3) spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    rho = np.sqrt(1.0 - z * z)
    return np.column_stack((rho * np.cos(phi), rho * np.sin(phi), z))


def skew(d: FloatArray) -> FloatArray:
    """[d]× for directions (n, 3) as (n, 3, 3)."""
    out = np.zeros((d.shape[0], 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -d[:, 2], d[:, 1]
    out[:, 1, 0], out[:, 1, 2] = d[:, 2], -d[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -d[:, 1], d[:, 0]
    return out


@functools.cache
def direction_maps(n: int) -> tuple[FloatArray, FloatArray]:
    """n directions on the sphere and, for each, M = [−I, [d]×] (n, 3, 6): δp = M (δo, δφ)."""
    directions = fibonacci_sphere(n)
    minus_eye = np.broadcast_to(-np.eye(3), (n, 3, 3))
    return directions, np.concatenate((minus_eye, skew(directions)), axis=2)


def point_mean_sq(covariance: FloatArray, maps: FloatArray) -> FloatArray:
    """E|δp|² [m²] of the homed point at 1 m along each direction, from its map M (n, 3, 6).

    δp = −δo + [p_c]× δφ (first order in the frame error), so E|δp|² = tr(M Σ Mᵀ); written out
    here independently of the closed forms under test.
    """
    result: FloatArray = np.sum((maps @ covariance) * maps, axis=(1, 2))
    return result


# --- covariance of a mean ---------------------------------------------------------------------


def test_mean_covariance_is_sample_covariance_over_n() -> None:
    rng = np.random.default_rng(1)
    window = rng.normal(size=(40, 3)) @ np.array(
        [[1.0, 0.2, 0.0], [0.0, 2.0, 0.5], [0.0, 0.0, 0.3]]
    )
    assert np.allclose(mean_covariance(window), np.cov(window.T) / 40, rtol=1e-12, atol=0.0)


def test_mean_covariance_needs_two_samples_of_three_coordinates() -> None:
    with pytest.raises(ValueError, match="at least 2 samples"):
        mean_covariance(np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        mean_covariance(np.zeros((5, 2)))


def test_isotropic_covariance() -> None:
    assert np.array_equal(isotropic_covariance(0.002), np.eye(3) * 4e-6)


# --- the Jacobian -----------------------------------------------------------------------------


@PROPERTY_SETTINGS
@given(three_point_sets(min_distance_m=0.05, min_angle_deg=10.0, max_distance_m=3.0))
def test_analytic_jacobian_matches_central_differences(pts: ThreePoints) -> None:
    points = np.concatenate((pts.p1, pts.p2, pts.p3))
    r0 = frame_from_points(pts.p1, pts.p2, pts.p3)
    numeric = np.empty((6, 9))
    for i in range(9):
        step = np.zeros(9)
        step[i] = FD_STEP_M
        plus = frame_error(pts.p1, r0, points + step)
        minus = frame_error(pts.p1, r0, points - step)
        numeric[:, i] = (plus - minus) / (2.0 * FD_STEP_M)
    analytic = frame_jacobian(pts.p1, pts.p2, pts.p3)
    scale = float(np.max(np.abs(analytic)))
    assert float(np.max(np.abs(analytic - numeric))) < 1e-6 * scale


def test_only_heights_off_the_plane_and_p1_p2_sideways_turn_the_frame() -> None:
    """In F_c: moving a point along x, or P3 along y, does not turn the frame (first order)."""
    p1, p2, p3 = np.zeros(3), np.array([0.4, 0.0, 0.0]), np.array([0.1, 0.3, 0.0])
    j = frame_jacobian(p1, p2, p3)
    phi = j[3:]
    assert np.allclose(phi[:, [0, 3, 6, 7]], 0.0, atol=1e-15)
    # Lifting P3 by h tilts about x by h/c; lifting P2 by h tilts about y by -h/a.
    assert phi[0, 8] == pytest.approx(1.0 / 0.3)
    assert phi[1, 5] == pytest.approx(-1.0 / 0.4)
    assert phi[2, 4] == pytest.approx(1.0 / 0.4)


# --- the reported figures against their definitions -------------------------------------------

_entry = st.floats(min_value=-2e-3, max_value=2e-3, allow_nan=False)
_factor = st.lists(_entry, min_size=9, max_size=9).map(lambda v: np.array(v).reshape(3, 3))


@PROPERTY_SETTINGS
@given(three_point_sets(min_distance_m=0.05, min_angle_deg=10.0), _factor, _factor, _factor)
def test_figures_match_their_definitions(
    pts: ThreePoints, l1: FloatArray, l2: FloatArray, l3: FloatArray
) -> None:
    covs = (l1 @ l1.T, l2 @ l2.T, l3 @ l3.T)
    fig = frame_uncertainty(pts.p1, pts.p2, pts.p3, *covs)
    cov = frame_covariance(pts.p1, pts.p2, pts.p3, *covs)
    r_bc = frame_from_points(pts.p1, pts.p2, pts.p3)
    cov_o_c = r_bc.T @ covs[0] @ r_bc
    assert fig.origin_mm == pytest.approx(
        1000.0 * math.sqrt(np.trace(covs[0])), rel=1e-9, abs=1e-12
    )
    assert np.allclose(
        fig.origin_c_mm.as_tuple(), 1000.0 * np.sqrt(np.diag(cov_o_c)), rtol=1e-9, atol=1e-9
    )
    # Axis k tilts by |δφ × e_k|: the RMS of that over the covariance of δφ.
    for k, axis_deg in enumerate((fig.x_axis_deg, fig.y_axis_deg, fig.z_axis_deg)):
        e_k = np.eye(3)[k][None, :]
        tilt = skew(e_k)[0]
        expected = math.degrees(math.sqrt(max(np.trace(tilt @ cov[3:, 3:] @ tilt.T), 0.0)))
        assert axis_deg == pytest.approx(expected, rel=1e-9, abs=1e-12)
    per_direction = point_mean_sq(cov, direction_maps(20_000)[1])
    assert fig.point_1m_mm == pytest.approx(1000.0 * math.sqrt(per_direction.mean()), rel=1e-3)
    worst_grid = 1000.0 * math.sqrt(per_direction.max())
    assert worst_grid * (1.0 - 1e-9) <= fig.point_1m_worst_mm <= worst_grid * (1.0 + 1e-3) + 1e-12


def test_worst_direction_in_the_hard_case() -> None:
    """Cross term orthogonal to the least uncertain rotation axis (the trust-region hard case)."""
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * 1e-6
    cov[3:, 3:] = np.diag([1e-6, 2e-6, 3e-6])
    # E[δφ δoᵀ] with g = E[δφ × δo] = (0, 0.5e-6, 0): (A − α_min I)⁺ g has norm 0.5 < 1.
    cov[3 + 2, 0] = cov[0, 3 + 2] = 0.25e-6
    cov[3 + 0, 2] = cov[2, 3 + 0] = -0.25e-6
    assert float(np.linalg.eigvalsh(cov).min()) > 0.0
    fig = uncertainty_figures(cov)
    worst_grid = 1000.0 * math.sqrt(point_mean_sq(cov, direction_maps(200_000)[1]).max())
    assert fig.point_1m_worst_mm == pytest.approx(worst_grid, rel=1e-4)


def test_no_cross_term_worst_direction_is_the_least_uncertain_rotation_axis() -> None:
    """P1 exact: no origin error, the worst point lies on the axis about which δφ is smallest."""
    p1, p2, p3 = np.zeros(3), np.array([0.5, 0.0, 0.0]), np.array([0.25, 0.4, 0.0])
    zero = np.zeros((3, 3))
    cov2, cov3 = isotropic_covariance(1e-3), isotropic_covariance(2e-3)
    fig = frame_uncertainty(p1, p2, p3, zero, cov2, cov3)
    cov_phi = frame_covariance(p1, p2, p3, zero, cov2, cov3)[3:, 3:]
    expected = math.sqrt(np.trace(cov_phi) - np.linalg.eigvalsh(cov_phi)[0])
    assert fig.origin_mm == 0.0
    assert fig.point_1m_worst_mm == pytest.approx(1000.0 * expected, rel=1e-9)


# --- Monte Carlo: the figures are honest ------------------------------------------------------

HOMINGS = 2000
WINDOW = 100
#: Per-sample noise: 0.3, 0.5 and 1.5 mm 1σ along axes turned away from F_b (a lighthouse's depth).
NOISE_AXES = Rotation.from_euler("zyx", [25.0, -40.0, 15.0], degrees=True).as_matrix()
NOISE_SAMPLE_COV = NOISE_AXES @ np.diag(np.array([0.3e-3, 0.5e-3, 1.5e-3]) ** 2) @ NOISE_AXES.T
TRUE_R_BC = Rotation.from_euler("zyx", [30.0, -20.0, 10.0], degrees=True).as_matrix()
TRUE_P1 = np.array([1.2, -0.4, 0.8])


@dataclass(frozen=True)
class Geometry:
    name: str
    p1_p2_m: float
    p1_p3_m: float
    angle_deg: float

    def points(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        a = math.radians(self.angle_deg)
        p2 = TRUE_P1 + TRUE_R_BC @ np.array([self.p1_p2_m, 0.0, 0.0])
        p3 = TRUE_P1 + TRUE_R_BC @ (self.p1_p3_m * np.array([math.cos(a), math.sin(a), 0.0]))
        return TRUE_P1, p2, p3


GEOMETRIES = (Geometry("well_spread", 0.5, 0.5, 60.0), Geometry("poorly_spread", 0.05, 0.05, 10.0))


def axis_angles_deg(r_hat: FloatArray) -> FloatArray:
    """Angle [deg] between each homing's axes and the true ones: (homings, 3)."""
    cos = np.einsum("nik,ik->nk", r_hat, TRUE_R_BC)
    sin = np.linalg.norm(np.cross(r_hat, TRUE_R_BC[None], axisa=1, axisb=1, axisc=1), axis=1)
    result: FloatArray = np.degrees(np.arctan2(sin, cos))
    return result


def rms(values: FloatArray, axis: int = 0) -> FloatArray:
    result: FloatArray = np.sqrt(np.mean(values**2, axis=axis))
    return result


def assert_within_20_percent(reported: float, empirical: float, what: str) -> None:
    assert abs(reported / empirical - 1.0) < 0.2, (
        f"{what}: reported {reported}, empirical {empirical}"
    )


@pytest.mark.parametrize("geometry", GEOMETRIES, ids=lambda g: g.name)
def test_monte_carlo_homings_match_reported_sigma(geometry: Geometry) -> None:
    rng = np.random.default_rng(20240613)
    p1, p2, p3 = geometry.points()
    truth = np.stack((p1, p2, p3))
    cov_mean = NOISE_SAMPLE_COV / WINDOW
    chol = np.linalg.cholesky(NOISE_SAMPLE_COV)
    windows = truth[None, :, None, :] + rng.standard_normal((HOMINGS, 3, WINDOW, 3)) @ chol.T
    means = windows.mean(axis=2)  # (homings, 3 points, 3)
    r_hat = np.stack([frame_from_points(m[0], m[1], m[2]) for m in means])

    reported = frame_uncertainty(p1, p2, p3, cov_mean, cov_mean, cov_mean)
    cov = frame_covariance(p1, p2, p3, cov_mean, cov_mean, cov_mean)

    # Origin: RMS radius and per-axis along F_c.
    d_origin_c = (means[:, 0] - TRUE_P1) @ TRUE_R_BC
    assert_within_20_percent(
        reported.origin_mm, 1000.0 * float(rms(np.linalg.norm(d_origin_c, axis=1))), "origin"
    )
    for k in range(3):
        assert_within_20_percent(
            reported.origin_c_mm.as_tuple()[k], 1000.0 * float(rms(d_origin_c[:, k])), f"origin {k}"
        )
    # Axes: RMS of the angle between each taught axis and the true one.
    angles = rms(axis_angles_deg(r_hat))
    for k, axis_deg in enumerate((reported.x_axis_deg, reported.y_axis_deg, reported.z_axis_deg)):
        assert_within_20_percent(axis_deg, float(angles[k]), f"axis {k}")

    # A fixed cell point 1 m from P1 homed with each taught frame: random and worst directions.
    def homed_error_mm(directions: FloatArray) -> FloatArray:
        p_b = TRUE_P1 + directions @ TRUE_R_BC.T
        homed = np.einsum("nji,nj->ni", r_hat, p_b - means[:, 0])
        error: FloatArray = 1000.0 * np.linalg.norm(homed - directions, axis=1)
        return error

    random_dirs = rng.standard_normal((HOMINGS, 3))
    random_dirs /= np.linalg.norm(random_dirs, axis=1, keepdims=True)
    assert_within_20_percent(
        reported.point_1m_mm, float(rms(homed_error_mm(random_dirs))), "point 1 m"
    )
    sphere, maps = direction_maps(20_000)
    worst_dir = sphere[int(np.argmax(point_mean_sq(cov, maps)))]
    worst = float(rms(homed_error_mm(np.broadcast_to(worst_dir, (HOMINGS, 3)))))
    assert_within_20_percent(reported.point_1m_worst_mm, worst, "point 1 m, worst direction")

    # As the service would report it: from each homing's own means and window covariances.
    own = [
        frame_uncertainty(
            means[i, 0],
            means[i, 1],
            means[i, 2],
            mean_covariance(windows[i, 0]),
            mean_covariance(windows[i, 1]),
            mean_covariance(windows[i, 2]),
        )
        for i in range(HOMINGS)
    ]
    assert_within_20_percent(
        float(rms(np.array([f.origin_mm for f in own]))),
        1000.0 * float(rms(np.linalg.norm(d_origin_c, axis=1))),
        "own origin",
    )
    own_axes = rms(np.array([(f.x_axis_deg, f.y_axis_deg, f.z_axis_deg) for f in own]))
    for k in range(3):
        assert_within_20_percent(float(own_axes[k]), float(angles[k]), f"own axis {k}")


def test_a_poorly_spread_frame_reports_a_larger_uncertainty() -> None:
    cov = NOISE_SAMPLE_COV / WINDOW
    well: FrameUncertainty = frame_uncertainty(*GEOMETRIES[0].points(), cov, cov, cov)
    poor: FrameUncertainty = frame_uncertainty(*GEOMETRIES[1].points(), cov, cov, cov)
    assert poor.origin_mm == pytest.approx(well.origin_mm)
    assert poor.x_axis_deg > 5.0 * well.x_axis_deg
    assert poor.z_axis_deg > 5.0 * well.z_axis_deg
    assert poor.point_1m_mm > 5.0 * well.point_1m_mm
