"""The one validator of a calibration state (contract §6): could teach and zero have made it?

Loading a file, the ``load`` command and every save run exactly this check, with the
parameters recorded in the state (the homing's points against the parameters they were
taught under, the zero offset against those in force when it was saved), so the service
never writes a file it would refuse to read, and never reads one that its own teach or zero
would have refused: every position
within the input bounds, P2 and P3 far enough from P1 and P3 off the X axis, each window's
spread within the limits, ``R_bc`` and the quality figures equal to what the points give,
unit quaternions, and a zero offset of the kind the state allows.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from ..contract.calibration import (
    AnyHoming,
    CalibrationState,
    FittedHoming,
    Homing,
    Window,
    ZeroOffset,
)
from ..contract.params import MAX_WINDOW, HomingParams
from ..contract.payloads import Quaternion, ToolOffset, Vector3
from .fitting import FitRejected, check_spread, fit_frame, fit_quality, fit_uncertainty
from .geometry import FrameRejected, frame_from_points, frame_quality
from .pivot import MAX_TIP_OFFSET_M
from .rotations import FloatArray, rotation_error
from .samples import MAX_ABS_POSITION_M
from .uncertainty import frame_uncertainty

STORED_TOLERANCE = 1e-6
"""How far a stored rotation may be from one (|q| − 1, RᵀR − I) and a stored derived figure
(R_bc, the quality figures) from its recomputed value. A saved state meets it to ~1e-15."""

MAX_ABS_ZERO_OFFSET_M = 2.0 * math.sqrt(3.0) * MAX_ABS_POSITION_M
_MAX_COV_M2 = 3.0 * MAX_ABS_POSITION_M**2  # a sample variance of positions within the bounds
"""Largest |coordinate| of a zero offset on the homed pose: the distance of two points
within the input bounds (a raw zero offset is a raw position, within MAX_ABS_POSITION_M)."""


def check_state(state: CalibrationState, params: HomingParams) -> str | None:
    """Why ``state`` is not one teach and zero could have produced, or None: the homing is
    checked against the parameters it records (those it was taught under), the zero offset
    against ``params`` (those in force when it was taken)."""
    for problem in _problems(state, params):
        return problem
    return None


def _problems(state: CalibrationState, params: HomingParams) -> Iterator[str]:
    homing, zero = state.homing, state.zero
    if isinstance(homing, FittedHoming):
        yield from _fitted_problems(homing, homing.parameters)
    elif homing is not None:
        yield from _homing_problems(homing, homing.parameters)
    if zero is not None:
        yield from _zero_problems(zero, homing, params)
    if state.tool is not None:
        yield from _tool_problems(state.tool)


def _homing_problems(homing: Homing, params: HomingParams) -> Iterator[str]:
    for name, window in (("p1", homing.p1), ("p2", homing.p2), ("p3", homing.p3)):
        yield from _window_problems(f"homing.{name}", window, params)
    p1, p2, p3 = (_array(w.position) for w in (homing.p1, homing.p2, homing.p3))
    try:
        quality = frame_quality(p1, p2, p3, params.min_point_distance_m, params.min_axis_angle_deg)
    except FrameRejected as rejected:
        yield f"the points define no frame ({rejected.code}): {rejected.message}"
        return
    r_bc = np.array(homing.r_bc, dtype=np.float64)
    if r_bc.shape != (3, 3) or not np.all(np.isfinite(r_bc)):
        yield "homing.r_bc is not a 3x3 matrix of finite numbers"
        return
    if np.linalg.det(r_bc) < 0.0:
        yield "homing.r_bc is a reflection, not a rotation matrix (det < 0)"
    elif rotation_error(r_bc) > STORED_TOLERANCE:
        yield "homing.r_bc is not a rotation matrix (not orthonormal)"
    elif not np.allclose(frame_from_points(p1, p2, p3), r_bc, rtol=0.0, atol=STORED_TOLERANCE):
        yield "homing.r_bc does not match the frame recomputed from p1, p2 and p3"
    yield from _uncertainty_problems(homing, p1, p2, p3)
    if homing.reference is not None:
        ref = homing.reference
        yield from _position_problems("homing.reference.position", ref.position, MAX_ABS_POSITION_M)
        yield from _unit_problems("homing.reference.orientation", ref.orientation)
        if not 1 <= ref.samples <= MAX_WINDOW:
            yield f"homing.reference.samples is {ref.samples}, not 1 … {MAX_WINDOW}"
    stored = homing.quality
    for field, value in (
        ("p1_p2_m", quality.p1_p2_m),
        ("p1_p3_m", quality.p1_p3_m),
        ("angle_deg", quality.angle_deg),
    ):
        if not math.isclose(getattr(stored, field), value, rel_tol=0.0, abs_tol=STORED_TOLERANCE):
            yield f"homing.quality.{field} is not what p1, p2 and p3 give ({value:.9g})"


def _uncertainty_problems(
    homing: Homing, p1: FloatArray, p2: FloatArray, p3: FloatArray
) -> Iterator[str]:
    """Each window's covariance is a covariance; the uncertainty is what they give."""
    covariances = []
    for name, window in (("p1", homing.p1), ("p2", homing.p2), ("p3", homing.p3)):
        if window.mean_covariance_m2 is None:
            continue
        c = np.array(window.mean_covariance_m2, dtype=np.float64)
        if c.shape != (3, 3) or not np.all(np.isfinite(c)) or np.max(np.abs(c)) > _MAX_COV_M2:
            yield f"homing.{name}.mean_covariance_m2 is not a finite 3x3 matrix of sane size"
            return
        if not np.allclose(c, c.T, rtol=0.0, atol=1e-18) or np.linalg.eigvalsh(c).min() < -1e-18:
            yield f"homing.{name}.mean_covariance_m2 is not symmetric positive semi-definite"
            return
        covariances.append(c)
    if len(covariances) < 3:
        if homing.uncertainty is not None:
            yield "homing.uncertainty is given without the covariances of all three windows"
        return
    expected = frame_uncertainty(p1, p2, p3, *covariances).model_dump()
    stored = None if homing.uncertainty is None else homing.uncertainty.model_dump()
    if stored is None or not _close(stored, expected):
        yield "homing.uncertainty is not what the windows' covariances give"


def _fitted_problems(homing: FittedHoming, params: HomingParams) -> Iterator[str]:
    """A fitted frame is what its points give: R_bc, the origin, the residuals, the
    uncertainty (the points themselves pass the rules a teach of them passes)."""
    for k, point in enumerate(homing.points, start=1):
        yield from _window_problems(f"homing.points[{k}].window", point.window, params)
        yield from _position_problems(f"homing.points[{k}].at_c", point.at_c, MAX_ABS_ZERO_OFFSET_M)
    at_c = np.array([p.at_c.as_tuple() for p in homing.points], dtype=np.float64).reshape(-1, 3)
    try:
        check_spread(at_c, params.min_point_distance_m, params.min_axis_angle_deg)
    except FitRejected as rejected:
        yield f"the points define no frame ({rejected.code}): {rejected.message}"
        return
    measured = np.array([p.window.position.as_tuple() for p in homing.points], dtype=np.float64)
    fit = fit_frame(at_c, measured)
    r_bc = np.array(homing.r_bc, dtype=np.float64)
    if r_bc.shape != (3, 3) or not np.all(np.isfinite(r_bc)):
        yield "homing.r_bc is not a 3x3 matrix of finite numbers"
        return
    if not np.allclose(fit.r_bc, r_bc, rtol=0.0, atol=STORED_TOLERANCE):
        yield "homing.r_bc does not match the frame fitted to the points"
    if not np.allclose(fit.origin, _array(homing.origin), rtol=0.0, atol=STORED_TOLERANCE):
        yield "homing.origin does not match the frame fitted to the points"
    stored = homing.quality
    residuals = np.array(stored.residuals_mm, dtype=np.float64)
    if residuals.shape != fit.residuals_mm.shape or not np.allclose(
        residuals, fit.residuals_mm, rtol=0.0, atol=STORED_TOLERANCE * 1000.0
    ):
        yield "homing.quality.residuals_mm are not what the points give"
    elif stored != fit_quality(
        at_c,
        measured,
        residuals,
        stored.outlier_mm,
        params.min_point_distance_m,
        params.min_axis_angle_deg,
    ):
        yield "homing.quality's RMS, worst point or outliers are not what its residuals give"
    covariances = [p.window.mean_covariance_m2 for p in homing.points]
    if any(c is None for c in covariances):
        if homing.uncertainty is not None:
            yield "homing.uncertainty is given without the covariances of all the windows"
        return
    arrays = [np.array(c, dtype=np.float64) for c in covariances]
    for k, c in enumerate(arrays, start=1):
        if c.shape != (3, 3) or not np.all(np.isfinite(c)) or np.max(np.abs(c)) > _MAX_COV_M2:
            yield f"homing.points[{k}].window.mean_covariance_m2 is not a sane 3x3 matrix"
            return
    expected = fit_uncertainty(at_c, fit.r_bc, arrays).model_dump()
    recorded = None if homing.uncertainty is None else homing.uncertainty.model_dump()
    if recorded is None or not _close(recorded, expected):
        yield "homing.uncertainty is not what the windows' covariances give"
    if homing.reference is not None:
        ref = homing.reference
        yield from _position_problems("homing.reference.position", ref.position, MAX_ABS_POSITION_M)
        yield from _unit_problems("homing.reference.orientation", ref.orientation)


def _close(a: object, b: object) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    assert isinstance(a, float) and isinstance(b, float)
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=STORED_TOLERANCE)


def _zero_problems(
    zero: ZeroOffset, homing: AnyHoming | None, params: HomingParams
) -> Iterator[str]:
    if zero.frame == "homed" and homing is None:
        yield "the zero offset was taken on a homed pose but there is no homing"
        return
    if zero.frame == "raw" and homing is not None:
        yield "the zero offset was taken on the raw pose but a homing is present"
        return
    bound = MAX_ABS_ZERO_OFFSET_M if zero.frame == "homed" else MAX_ABS_POSITION_M
    yield from _position_problems("zero.position", zero.position, bound)
    yield from _unit_problems("zero.orientation", zero.orientation)
    yield from _spread_problems("zero", zero, params)


def _window_problems(name: str, window: Window, params: HomingParams) -> Iterator[str]:
    yield from _position_problems(f"{name}.position", window.position, MAX_ABS_POSITION_M)
    yield from _unit_problems(f"{name}.orientation", window.orientation)
    yield from _spread_problems(name, window, params)


def _spread_problems(name: str, window: Window | ZeroOffset, params: HomingParams) -> Iterator[str]:
    if not 1 <= window.samples <= MAX_WINDOW:
        yield f"{name}.samples is {window.samples}, not 1 … {MAX_WINDOW}"
    if window.spread_mm > params.max_spread_mm or window.spread_deg > params.max_spread_deg:
        yield (
            f"{name} spread {window.spread_mm:g} mm / {window.spread_deg:g} deg is beyond the "
            f"limits {params.max_spread_mm:g} mm / {params.max_spread_deg:g} deg: the tracker moved"
        )
    tolerance = STORED_TOLERANCE * 1000.0  # the figures are in mm and deg
    if (
        window.rms_mm > window.spread_mm + tolerance
        or window.rms_deg > window.spread_deg + tolerance
    ):
        yield f"{name} has an RMS spread larger than its peak spread"


def _tool_problems(tool: ToolOffset) -> Iterator[str]:
    """A tip within MAX_TIP_OFFSET_M of the tracker (what a pivot accepts), a pivot point
    within the bounds of a tip position."""
    yield from _position_problems("tool.tip_offset_m", tool.tip_offset_m, MAX_TIP_OFFSET_M)
    tip = _array(tool.tip_offset_m)
    if np.all(np.isfinite(tip)) and float(np.linalg.norm(tip)) > MAX_TIP_OFFSET_M:
        yield f"tool.tip_offset_m is more than {MAX_TIP_OFFSET_M:g} m from the tracker"
    bound = MAX_ABS_POSITION_M + MAX_TIP_OFFSET_M
    yield from _position_problems("tool.pivot_b", tool.pivot_b, bound)


def _position_problems(name: str, p: Vector3, bound: float) -> Iterator[str]:
    if not all(math.isfinite(v) and abs(v) <= bound for v in p.as_tuple()):
        yield f"{name} is not finite or beyond ±{bound:g} m"


def _unit_problems(name: str, q: Quaternion) -> Iterator[str]:
    norm = math.sqrt(sum(v * v for v in q.wxyz()))
    if not abs(norm - 1.0) <= STORED_TOLERANCE:
        yield f"{name} is not a unit quaternion (norm {norm:.9g})"


def _array(v: Vector3) -> FloatArray:
    return np.array(v.as_tuple(), dtype=np.float64)
