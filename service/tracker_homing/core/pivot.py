"""Pivot calibration of a tool tip (contract §10): pure maths, no I/O.

With the tool's tip resting in a fixed divot while the tracker turns about it, every raw
sample i (tracker origin ``p_i`` in F_b [m], orientation ``R_i`` = R_b,tr) satisfies

    R_i t_tr + p_i = p_pivot

for the tip offset ``t_tr`` (in F_tr [m]) and the pivot point ``p_pivot`` (in F_b [m]). Stacked
over the window this is the linear system ``[R_i  −I] [t_tr; p_pivot] = −p_i`` (3N × 6), solved
in the least-squares sense. The residual of a sample is ``|R_i t_tr + p_i − p_pivot|``; the
window's ``rms_mm`` is their RMS. The system is well posed only when the window turns about
at least two axes; :func:`rotation_range_deg` (the largest angle between two orientations of
the window) is what the service checks before trusting a solution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .rotations import FloatArray, Quat, Vec3

_CHUNK = 2048
"""Rows of the pairwise-angle block computed at once in :func:`rotation_range_deg`."""


@dataclass(frozen=True)
class PivotSolution:
    """The least-squares tip offset and pivot point of one window, with its figures."""

    tip_offset_tr: FloatArray
    """t_tr: the tip in the tracker frame F_tr [m]."""
    pivot_b: FloatArray
    """p_pivot: the divot in the base frame F_b [m]."""
    rms_mm: float
    """RMS over the samples of |R_i t_tr + p_i − p_pivot| [mm]."""
    rotation_range_deg: float
    """The largest angle between two orientations of the window [deg]."""


def solve_pivot(positions_b: FloatArray, rotations_b: FloatArray) -> PivotSolution:
    """Least squares of ``R_i t_tr + p_i = p_pivot`` over a window.

    ``positions_b``: (N, 3) tracker origins in F_b [m]; ``rotations_b``: (N, 3, 3) R_b,tr.
    ValueError for fewer than two samples or mismatched shapes.
    """
    p = np.asarray(positions_b, dtype=np.float64)
    r = np.asarray(rotations_b, dtype=np.float64)
    n = p.shape[0]
    if n < 2 or p.shape != (n, 3) or r.shape != (n, 3, 3):
        raise ValueError(f"a pivot needs N >= 2 positions (N, 3) and rotations (N, 3, 3), not {n}")
    a = np.empty((n, 3, 6))
    a[:, :, :3] = r
    a[:, :, 3:] = -np.eye(3)
    x, *_ = np.linalg.lstsq(a.reshape(3 * n, 6), -p.reshape(3 * n), rcond=None)
    tip, pivot = x[:3], x[3:]
    residuals = r @ tip + p - pivot
    rms_m = math.sqrt(float(np.mean(np.einsum("ij,ij->i", residuals, residuals))))
    return PivotSolution(tip, pivot, rms_m * 1000.0, rotation_range_deg(r))


def rotation_range_deg(rotations: FloatArray) -> float:
    """The largest angle between two of the rotations (N, 3, 3) [deg], exactly.

    The angle between R_i and R_j is ``acos((⟨R_i, R_j⟩_F − 1) / 2)``: with each matrix as a
    9-vector v_i, the farthest pair is the one with the smallest dot product. A few
    farthest-point sweeps (O(N) each) give a pair, hence a lower bound L; by the triangle
    inequality on the angle metric, a pair farther than L needs ``d(c, i) + d(c, j) > L`` for
    the window's first rotation c, so only rotations with ``d(c, i) > L − max_j d(c, j)`` are
    compared pairwise (in blocks). For a window that covers its range evenly that is a small
    part of it; the result is exact in every case.
    """
    v = np.asarray(rotations, dtype=np.float64).reshape(-1, 9)
    if v.shape[0] < 2:
        return 0.0

    def angles_to(k: int) -> FloatArray:
        cosines = np.clip((v @ v[k] - 1.0) * 0.5, -1.0, 1.0)
        angles: FloatArray = np.arccos(cosines)
        return angles

    from_first = angles_to(0)
    far = int(np.argmax(from_first))
    best = float(from_first[far])
    for _ in range(8):  # farthest-point sweeps: each step can only widen the pair
        sweep = angles_to(far)
        nxt = int(np.argmax(sweep))
        if float(sweep[nxt]) <= best:
            break
        best, far = float(sweep[nxt]), nxt
    candidates = v[from_first > best - float(from_first.max())]
    for start in range(0, candidates.shape[0], _CHUNK):
        block = candidates[start : start + _CHUNK] @ candidates.T
        smallest = float(block.min())
        best = max(best, math.acos(min(1.0, max(-1.0, (smallest - 1.0) * 0.5))))
    return math.degrees(best)


MAX_TIP_OFFSET_M = 2.0
"""Farthest a tool tip may be from the tracker origin [m]: a pivot that finds one farther is
refused, a file that holds one is invalid."""


def tip_position(p: Vec3, q: Quat, t: Vec3) -> Vec3:
    """``p + R(q) t``: the tip in F_b [m] of a tracker at ``p`` [m] with orientation ``q``
    (w, x, y, z; any non-zero norm) carrying the tip ``t`` in F_tr [m]. Plain floats: it runs
    once per sample."""
    w, x, y, z = q
    tx, ty, tz = t
    k = 2.0 / (w * w + x * x + y * y + z * z)
    cx, cy, cz = y * tz - z * ty, z * tx - x * tz, x * ty - y * tx  # u × t
    dx, dy, dz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx  # u × (u × t)
    return (
        p[0] + tx + k * (w * cx + dx),
        p[1] + ty + k * (w * cy + dy),
        p[2] + tz + k * (w * cz + dz),
    )
