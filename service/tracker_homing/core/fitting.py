"""A frame fitted to N points of known position (contract §10): rigid least squares.

Each point k has a known position ``c_k`` in F_c [m] and a measured (averaged) position
``m_k`` in F_b [m]. The fit finds the proper rotation ``R_bc`` and the origin ``o`` (O_c in
F_b) that minimise ``Σ |R_bc c_k + o − m_k|²``, without scale (Kabsch/Umeyama: the SVD of
the cross-covariance of the centred points, with the sign of the last singular vector chosen
so that det R_bc = +1). The homed pose is then ``p_c = R_bcᵀ (p_b − o)``, as for the
three-point frame with ``o = P1``.

Its 1σ uncertainty is carried to first order like the three-point frame's
(:mod:`~tracker_homing.core.uncertainty`): with the frame error ``(δo, δφ)`` in F_c
(``δo = R_bcᵀ δorigin``, ``R_bc,fitted = R_bc exp([δφ]×)``), a point's error seen in F_c is
``R_bcᵀ δm_k = δo − [c_k]× δφ = A_k (δo, δφ)``; the unweighted least squares estimate is
``H⁻¹ Σ A_kᵀ R_bcᵀ δm_k`` with ``H = Σ A_kᵀ A_k``, so its covariance is
``H⁻¹ (Σ A_kᵀ R_bcᵀ Σ_k R_bc A_k) H⁻¹``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..contract.payloads import FitQuality, FrameUncertainty
from .rotations import FloatArray
from .uncertainty import uncertainty_figures

MIN_FIT_POINTS = 3
MAX_FIT_POINTS = 32
FitRefusal = Literal["too_few_points", "too_many_points", "too_close", "collinear"]


class FitRejected(Exception):
    """The points define no frame: ``too_few_points``, ``too_close`` or ``collinear``."""

    def __init__(self, code: FitRefusal, message: str) -> None:
        super().__init__(message)
        self.code: FitRefusal = code
        self.message = message


@dataclass(frozen=True)
class RigidFit:
    """The fitted frame: ``r_bc`` (F_c → F_b), ``origin`` O_c in F_b [m], and the residual
    of each point [mm], in the order given."""

    r_bc: FloatArray
    origin: FloatArray
    residuals_mm: FloatArray


def check_spread(at_c: FloatArray, min_distance_m: float, min_angle_deg: float) -> None:
    """Raises :class:`FitRejected` unless the known points ``(N, 3)`` [m, F_c] fix a frame.

    There must be 3 to 32 of them; they must span at least ``min_distance_m`` (the largest
    singular value of the centred points, over √N: their RMS extent along the main direction)
    and not lie on a line: their RMS extent across the main direction must be at least
    ``sin(min_axis_angle_deg)`` times that along it (as the three-point rule keeps P3
    off the X axis). The measured points are never judged here: their fit is.
    """
    n = at_c.shape[0]
    if n < MIN_FIT_POINTS:
        raise FitRejected(
            "too_few_points",
            f"a fit needs at least {MIN_FIT_POINTS} points of known position, not {n}; "
            "teach more with teach --at X Y Z",
        )
    if n > MAX_FIT_POINTS:
        raise FitRejected(
            "too_many_points", f"a fit takes at most {MAX_FIT_POINTS} points, not {n}"
        )
    singular = np.linalg.svd(at_c - at_c.mean(axis=0), compute_uv=False) / math.sqrt(n)
    if singular[0] < min_distance_m:
        raise FitRejected(
            "too_close",
            f"the known points lie within {singular[0] * 1000:.1f} mm (RMS) of their centre; "
            f"they must spread at least {min_distance_m * 1000:.1f} mm",
        )
    ratio = float(singular[1] / singular[0])
    limit = math.sin(math.radians(min_angle_deg))
    if ratio < limit:
        raise FitRejected(
            "collinear",
            f"the known points lie nearly on a line (extent across it {ratio:.3f} of that "
            f"along it, at least {limit:.3f} needed): add a point off that line",
        )


def fit_frame(at_c: FloatArray, measured_b: FloatArray) -> RigidFit:
    """The rigid least-squares frame that carries the known points ``at_c`` ``(N, 3)`` [m, F_c]
    onto the measured ones ``measured_b`` ``(N, 3)`` [m, F_b] (N ≥ 3, not on a line)."""
    centre_c, centre_b = at_c.mean(axis=0), measured_b.mean(axis=0)
    cross = (at_c - centre_c).T @ (measured_b - centre_b)  # Σ c_k m_kᵀ, centred
    u, _, vt = np.linalg.svd(cross)
    sign = 1.0 if np.linalg.det(vt.T @ u.T) >= 0.0 else -1.0
    r_bc: FloatArray = vt.T @ np.diag([1.0, 1.0, sign]) @ u.T
    origin: FloatArray = centre_b - r_bc @ centre_c
    residuals: FloatArray = np.linalg.norm(at_c @ r_bc.T + origin - measured_b, axis=1) * 1000.0
    return RigidFit(r_bc=r_bc, origin=origin, residuals_mm=residuals)


def fit_quality(
    at_c: FloatArray,
    measured_b: FloatArray,
    residuals_mm: FloatArray,
    outlier_mm: float,
    min_distance_m: float,
    min_angle_deg: float,
) -> FitQuality:
    """The fit of all the points judged: their residuals [mm], RMS, the worst point, and the
    outliers (numbered from 1).

    One bad point pulls the least-squares frame towards itself, so that good points show
    residuals too; outliers are therefore found by successive rejection: the worst point
    over ``outlier_mm`` is an outlier, the frame is fitted again without it, and so on while
    the points left still fix a frame (:func:`check_spread`) and more than three are left;
    the points still over ``outlier_mm`` when it stops are outliers too.
    """
    values = [float(r) for r in residuals_mm]
    kept = list(range(len(values)))
    outliers: list[int] = []
    current = residuals_mm
    while len(kept) > MIN_FIT_POINTS:
        worst = int(np.argmax(current))
        if current[worst] <= outlier_mm:
            break
        rest = kept[:worst] + kept[worst + 1 :]
        try:
            check_spread(at_c[rest], min_distance_m, min_angle_deg)
        except FitRejected:
            break
        outliers.append(kept[worst] + 1)
        kept = rest
        current = fit_frame(at_c[kept], measured_b[kept]).residuals_mm
    outliers += [kept[k] + 1 for k, r in enumerate(current) if r > outlier_mm]
    return FitQuality(
        residuals_mm=values,
        rms_mm=math.sqrt(sum(r * r for r in values) / len(values)),
        worst_point=int(np.argmax(residuals_mm)) + 1,
        outliers=sorted(outliers),
        outlier_mm=outlier_mm,
    )


def fit_covariance(
    at_c: FloatArray, r_bc: FloatArray, covariances_b: Sequence[FloatArray]
) -> FloatArray:
    """Covariance ``(6, 6)`` of ``(δo [m], δφ [rad])`` in F_c of the fitted frame, from the
    covariances ``(3, 3)`` [m², F_b] of the measured points' means (independent windows)."""
    hessian = np.zeros((6, 6))
    middle = np.zeros((6, 6))
    for c, cov in zip(at_c, covariances_b, strict=True):
        a = np.zeros((3, 6))
        a[:, :3] = np.eye(3)
        a[:, 3:] = -_skew(c)
        hessian += a.T @ a
        middle += a.T @ (r_bc.T @ cov @ r_bc) @ a
    inverse = np.linalg.inv(hessian)
    covariance = inverse @ middle @ inverse
    symmetric: FloatArray = 0.5 * (covariance + covariance.T)
    return symmetric


def fit_uncertainty(
    at_c: FloatArray, r_bc: FloatArray, covariances_b: Sequence[FloatArray]
) -> FrameUncertainty:
    """The 1σ figures of the fitted frame (as the three-point frame's)."""
    return uncertainty_figures(fit_covariance(at_c, r_bc, covariances_b))


def _skew(v: FloatArray) -> FloatArray:
    """``[v]×``: ``[v]× w = v × w``."""
    x, y, z = (float(c) for c in v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
