"""Averaging a window of raw samples (contract §3): mean pose, peak and RMS spread.

Positions are averaged arithmetically; orientations by the chordal L2 mean (blind to
quaternion signs). The spread figures are distances [mm] and angles [deg] of each sample to
the window's mean: the peak is what the ``moved`` rule checks (a 10 mm jump late in a window
is caught as surely as one in the middle), the RMS is reported beside it. The covariance of
the mean position is kept for the uncertainty of a homing (:mod:`.uncertainty`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..contract.calibration import Window
from ..contract.payloads import Quaternion, Vector3
from .rotations import (
    FloatArray,
    Quat,
    Vec3,
    angles_to_deg,
    chordal_mean,
    matrix_to_quat,
    quats_to_matrices,
)
from .uncertainty import mean_covariance


@dataclass(frozen=True)
class WindowMean:
    """The mean of a window: ``position`` p_b [m], ``rotation`` R_b,tr, and its ``window``."""

    position: FloatArray
    rotation: FloatArray
    window: Window
    positions: FloatArray
    """The window's positions ``(N, 3)`` [m], for statistics that need them."""


def average(positions: list[Vec3], quats: list[Quat]) -> WindowMean:
    """Mean pose and spread of a window of samples (``positions`` [m], unit ``quats`` w x y z)."""
    points = np.array(positions, dtype=np.float64)
    rotations = quats_to_matrices(np.array(quats, dtype=np.float64))
    p_mean = points.mean(axis=0)
    r_mean = chordal_mean(rotations)
    distances_mm = np.linalg.norm(points - p_mean, axis=1) * 1000.0
    angles_deg = angles_to_deg(rotations, r_mean)
    window = Window(
        position=Vector3.of(p_mean),
        orientation=Quaternion.of_wxyz(matrix_to_quat(r_mean)),
        samples=len(positions),
        spread_mm=float(distances_mm.max()),
        spread_deg=float(angles_deg.max()),
        rms_mm=float(np.sqrt(np.mean(distances_mm**2))),
        rms_deg=float(np.sqrt(np.mean(angles_deg**2))),
        mean_covariance_m2=mean_covariance(points).tolist() if len(points) > 1 else None,
    )
    return WindowMean(p_mean, r_mean, window, points)
