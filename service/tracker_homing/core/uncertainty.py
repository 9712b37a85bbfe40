"""1σ uncertainty of a frame taught with three points (docs/trust-maths.md).

Each averaged point P_k (F_b, metres) comes with the 3x3 covariance of its mean
[m²]; the three windows are independent. The errors are carried to first order
through :func:`~tracker_homing.core.geometry.frame_from_points` with an analytic
Jacobian. The frame's error is ``(δo, δφ)``: ``δo = R_bcᵀ δP1`` the origin error
in F_c [m] and ``δφ`` the small rotation in F_c [rad] with
``R_bc,taught = R_bc exp([δφ]×)``.
"""

from __future__ import annotations

import math

import numpy as np

from ..contract.payloads import FrameUncertainty, Vector3
from .geometry import frame_from_points
from .rotations import FloatArray

#: Distance [m] from P1 of the homed point whose uncertainty is reported.
POINT_DISTANCE_M = 1.0

# Bisection steps of the worst-direction search; each halves a bracket of width |h|.
_BISECTION_STEPS = 200


def mean_covariance(window: FloatArray) -> FloatArray:
    """Covariance [m²] of the mean of a window of positions ``(N, 3)`` [m]: sample covariance / N.

    Raises ``ValueError`` for fewer than two samples (one sample says nothing about its noise).
    """
    if window.ndim != 2 or window.shape[1] != 3:
        raise ValueError(f"a window of positions is (N, 3), not {window.shape}")
    n = window.shape[0]
    if n < 2:
        raise ValueError("the uncertainty of a mean needs at least 2 samples")
    deviations = window - window.mean(axis=0)
    covariance: FloatArray = deviations.T @ deviations / ((n - 1) * n)
    return covariance


def isotropic_covariance(sigma_m: float) -> FloatArray:
    """Covariance [m²] of a mean whose standard error is ``sigma_m`` [m] along every axis."""
    covariance: FloatArray = np.eye(3) * sigma_m**2
    return covariance


def frame_jacobian(p1: FloatArray, p2: FloatArray, p3: FloatArray) -> FloatArray:
    """Jacobian ``(6, 9)`` of ``(δo, δφ)`` (F_c) with respect to ``(δP1, δP2, δP3)`` (F_b).

    With u = P2 − P1 = a·x and v = P3 − P1 = b·x + c·y (c > 0) in F_c, and δu, δv in F_c:
    ``δφ_x = (δv_z − (b/a) δu_z)/c``, ``δφ_y = −δu_z/a``, ``δφ_z = δu_y/a``. The points must
    define a frame (they passed :func:`~tracker_homing.core.geometry.frame_quality`).
    """
    r_bc = frame_from_points(p1, p2, p3)
    a = float(np.linalg.norm(p2 - p1))
    v_c = r_bc.T @ (p3 - p1)
    b, c = float(v_c[0]), float(v_c[1])
    # Rows δφ_x, δφ_y, δφ_z; columns (δu_c, δv_c) in F_c.
    phi_uv = np.zeros((3, 6))
    phi_uv[0, 2] = -b / (a * c)
    phi_uv[0, 5] = 1.0 / c
    phi_uv[1, 2] = -1.0 / a
    phi_uv[2, 1] = 1.0 / a
    phi_u, phi_v = phi_uv[:, :3], phi_uv[:, 3:]
    jacobian = np.zeros((6, 9))
    jacobian[:3, :3] = r_bc.T
    jacobian[3:, 0:3] = -(phi_u + phi_v) @ r_bc.T
    jacobian[3:, 3:6] = phi_u @ r_bc.T
    jacobian[3:, 6:9] = phi_v @ r_bc.T
    return jacobian


def frame_covariance(
    p1: FloatArray,
    p2: FloatArray,
    p3: FloatArray,
    cov_p1: FloatArray,
    cov_p2: FloatArray,
    cov_p3: FloatArray,
) -> FloatArray:
    """Covariance ``(6, 6)`` of ``(δo [m], δφ [rad])`` in F_c from the points' mean covariances
    ``(3, 3)`` [m²] in F_b (independent windows): ``J Σ Jᵀ`` with Σ block-diagonal."""
    jacobian = frame_jacobian(p1, p2, p3)
    covariance = np.zeros((6, 6))
    for k, cov in enumerate((cov_p1, cov_p2, cov_p3)):
        block = jacobian[:, 3 * k : 3 * k + 3]
        covariance += block @ cov @ block.T
    symmetric: FloatArray = 0.5 * (covariance + covariance.T)
    return symmetric


def frame_uncertainty(
    p1: FloatArray,
    p2: FloatArray,
    p3: FloatArray,
    cov_p1: FloatArray,
    cov_p2: FloatArray,
    cov_p3: FloatArray,
) -> FrameUncertainty:
    """The 1σ figures of the frame taught from P1, P2, P3 [m, F_b], given the covariances
    [m², F_b] of their means."""
    return uncertainty_figures(frame_covariance(p1, p2, p3, cov_p1, cov_p2, cov_p3))


def uncertainty_figures(covariance: FloatArray) -> FrameUncertainty:
    """The 1σ figures of a frame error covariance ``(6, 6)`` of ``(δo [m], δφ [rad])`` in F_c."""
    cov_o, cov_phi = covariance[:3, :3], covariance[3:, 3:]
    var_phi = np.diag(cov_phi)
    sigma_o = np.sqrt(np.maximum(np.diag(cov_o), 0.0))
    trace_o = float(np.trace(cov_o))
    trace_phi = float(np.trace(cov_phi))
    r = POINT_DISTANCE_M
    # Mean over unit directions d of E|δp|² = tr Σo + r²(tr Σφ − dᵀΣφd) − 2r g·d (E[ddᵀ] = I/3).
    mean_sq = trace_o + r * r * (2.0 / 3.0) * trace_phi
    worst_sq = trace_o + r * r * (trace_phi - _min_on_sphere(cov_phi, _cross_term(covariance) / r))

    def axis_deg(k: int) -> float:
        tilt = sum(float(var_phi[j]) for j in range(3) if j != k)
        return math.degrees(math.sqrt(max(tilt, 0.0)))

    return FrameUncertainty(
        origin_mm=math.sqrt(max(trace_o, 0.0)) * 1000.0,
        origin_c_mm=Vector3.of(sigma_o * 1000.0),
        x_axis_deg=axis_deg(0),
        y_axis_deg=axis_deg(1),
        z_axis_deg=axis_deg(2),
        point_1m_mm=math.sqrt(max(mean_sq, 0.0)) * 1000.0,
        point_1m_worst_mm=math.sqrt(max(worst_sq, 0.0)) * 1000.0,
    )


def _cross_term(covariance: FloatArray) -> FloatArray:
    """g = E[δφ × δo] [m·rad], so that E[δoᵀ (d × δφ)] = g·d."""
    c = covariance[3:, :3]  # E[δφ δoᵀ]
    return np.array([c[1, 2] - c[2, 1], c[2, 0] - c[0, 2], c[0, 1] - c[1, 0]])


def _min_on_sphere(a: FloatArray, h: FloatArray) -> float:
    """min of dᵀ A d + 2 hᵀ d over unit vectors d (A symmetric 3x3).

    By strong duality of this trust-region problem the minimum is the supremum over
    λ < α_min of the concave ψ(λ) = λ − Σ h_i'²/(α_i − λ) (eigenbasis of A). ψ rises
    while Σ h_i'²/(α_i − λ)² < 1; the root lies in [α_min − |h|, α_min) and is found by
    bisection, which also covers the hard case (h ⟂ the lowest eigenvector).
    """
    alphas, vectors = np.linalg.eigh(a)
    h2 = (vectors.T @ h) ** 2
    lo, hi = float(alphas[0]) - float(np.linalg.norm(h)), float(alphas[0])
    if lo == hi:  # h = 0 (or below rounding of α_min): the minimum is α_min.
        return hi
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if float(np.sum(h2 / (alphas - mid) ** 2)) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo - float(np.sum(h2 / (alphas - lo)))
