"""The pivot solver (contract §10): least squares of R_i t_tr + p_i = p_pivot, its RMS residual
and the rotation range of a window.

Windows are built with scipy from a known tip offset and pivot point (the tip stays in the
divot while the tracker wobbles about it), with noise drawn here; expected values come from
that truth and that noise, never from the code under test.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pytest
from scipy.spatial.transform import Rotation

from tracker_homing.core.pivot import rotation_range_deg, solve_pivot, tip_position

FloatArray = npt.NDArray[np.float64]

TIP_TR = np.array([0.012, -0.034, 0.151])  # the tip in F_tr [m]: a 155 mm pointer
PIVOT_B = np.array([0.8, -1.3, 0.95])  # the divot in F_b [m]
HOLD = Rotation.from_euler("ZYX", [40.0, -15.0, 100.0], degrees=True)  # R_b,tr upright


@dataclass(frozen=True)
class Wobble:
    """A pivot window: what the tracker reports, and the noise that was added."""

    positions: FloatArray  # (N, 3) noisy tracker origins in F_b [m]
    rotations: FloatArray  # (N, 3, 3) noisy R_b,tr
    truth_rms_mm: float  # RMS of |R_i t + p_i − p_pivot| with the TRUE t and p_pivot


def cone(n: int, tilt_deg: float, turns: float = 2.0) -> Rotation:
    """``n`` orientations tilted by ``tilt_deg`` about HOLD, the tilt's direction going round."""
    phase = np.linspace(0.0, 2.0 * math.pi * turns, n, endpoint=False)
    axes = np.column_stack((np.cos(phase), np.sin(phase), np.zeros(n)))
    return HOLD * Rotation.from_rotvec(axes * math.radians(tilt_deg))


def wobble(
    n: int = 500,
    tilt_deg: float = 30.0,
    noise_mm: float = 0.3,
    noise_deg: float = 0.05,
    seed: int = 1,
    tip: FloatArray = TIP_TR,
) -> Wobble:
    """The window of a tracker turning about a tip fixed at PIVOT_B, with Gaussian noise
    (position per axis; orientation as a rotation vector in the tracker frame)."""
    rng = np.random.default_rng(seed)
    true_r = cone(n, tilt_deg)
    true_p = PIVOT_B - true_r.apply(tip)
    n_p = rng.normal(size=(n, 3)) * noise_mm * 1e-3
    n_r = rng.normal(size=(n, 3)) * math.radians(noise_deg)
    noisy_r = true_r * Rotation.from_rotvec(n_r)
    positions = true_p + n_p
    truth_residuals = noisy_r.apply(tip) + positions - PIVOT_B
    truth_rms = math.sqrt(float(np.mean(np.sum(truth_residuals**2, axis=1)))) * 1000.0
    return Wobble(positions, noisy_r.as_matrix(), truth_rms)


def brute_force_range_deg(rotations: Rotation) -> float:
    """The largest angle of R_i⁻¹ R_j over all pairs, by scipy."""
    n = len(rotations)
    return max(
        float(np.degrees((rotations[i].inv() * rotations[j]).magnitude()))
        for i, j in itertools.combinations(range(n), 2)
    )


def test_noise_free_wobble_gives_the_tip_and_pivot_exactly() -> None:
    w = wobble(n=60, noise_mm=0.0, noise_deg=0.0)
    solution = solve_pivot(w.positions, w.rotations)
    np.testing.assert_allclose(solution.tip_offset_tr, TIP_TR, atol=1e-9, rtol=0)
    np.testing.assert_allclose(solution.pivot_b, PIVOT_B, atol=1e-9, rtol=0)
    assert solution.rms_mm == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_a_noisy_wobble_gives_the_tip_within_half_a_millimetre(seed: int) -> None:
    """0.3 mm / 0.05 deg noise, 500 samples over ±30°: |t − t_true| < 0.5 mm and the RMS within
    20 % of the truth's residual RMS (the least-squares RMS may only be a little below it)."""
    w = wobble(seed=seed)
    solution = solve_pivot(w.positions, w.rotations)
    error_mm = float(np.linalg.norm(solution.tip_offset_tr - TIP_TR)) * 1000.0
    assert error_mm < 0.5, error_mm
    assert float(np.linalg.norm(solution.pivot_b - PIVOT_B)) * 1000.0 < 0.5
    assert solution.rms_mm == pytest.approx(w.truth_rms_mm, rel=0.2)
    assert solution.rms_mm <= w.truth_rms_mm  # the truth is one candidate of the minimum


def test_the_rms_is_that_of_the_solution_s_own_residuals() -> None:
    w = wobble(n=200, seed=7)
    solution = solve_pivot(w.positions, w.rotations)
    residuals = (
        np.einsum("nij,j->ni", w.rotations, solution.tip_offset_tr) + w.positions - solution.pivot_b
    )
    expected = math.sqrt(float(np.mean(np.sum(residuals**2, axis=1)))) * 1000.0
    assert solution.rms_mm == pytest.approx(expected, rel=1e-12)


def test_the_rotation_range_of_a_cone_is_twice_its_tilt() -> None:
    """Tilts of ±a about two opposite directions are 2a apart; the solution reports it."""
    w = wobble(n=400, tilt_deg=12.5, noise_mm=0.0, noise_deg=0.0)
    assert solve_pivot(w.positions, w.rotations).rotation_range_deg == pytest.approx(25.0, abs=1e-6)


@pytest.mark.parametrize(
    "rotations",
    [
        Rotation.random(150, random_state=3),  # anywhere: ranges near 180°
        cone(120, 9.0)
        * Rotation.from_rotvec(np.random.default_rng(5).normal(size=(120, 3)) * 0.02),
        Rotation.from_rotvec(np.random.default_rng(6).normal(size=(90, 3)) * 0.05),
        Rotation.from_rotvec([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),  # no rotation at all
    ],
    ids=["random", "noisy-cone", "small-cloud", "still"],
)
def test_the_rotation_range_is_the_largest_pairwise_angle(rotations: Rotation) -> None:
    assert rotation_range_deg(rotations.as_matrix()) == pytest.approx(
        brute_force_range_deg(rotations), abs=1e-6
    )


def test_the_rotation_range_of_the_largest_window_is_exact() -> None:
    """20000 orientations (the largest pivot window): the pruning leaves few pairs."""
    rng = np.random.default_rng(8)
    rotations = cone(20_000, 25.0, turns=7.0) * Rotation.from_rotvec(
        rng.normal(size=(20_000, 3)) * 0.01
    )
    got = rotation_range_deg(rotations.as_matrix())
    quats = rotations.as_quat()  # exact reference: the smallest |q_i · q_j| over all pairs
    smallest = min(
        float(np.abs(quats[i : i + 2000] @ quats.T).min()) for i in range(0, 20_000, 2000)
    )
    assert got == pytest.approx(math.degrees(2.0 * math.acos(min(1.0, smallest))), abs=1e-5)


def test_a_window_of_one_sample_has_no_solution() -> None:
    w = wobble(n=1)
    with pytest.raises(ValueError):
        solve_pivot(w.positions, w.rotations)


@pytest.mark.parametrize("seed", range(5))
def test_the_tip_position_is_the_origin_plus_the_rotated_offset(seed: int) -> None:
    rng = np.random.default_rng(seed)
    r = Rotation.random(random_state=seed)
    p, t = rng.normal(size=3), rng.normal(size=3) * 0.2
    x, y, z, w = r.as_quat() * (1.0 + 1e-4)  # a quaternion a little off unit norm
    got = tip_position(tuple(p), (w, x, y, z), tuple(t))
    np.testing.assert_allclose(got, p + r.apply(t), atol=1e-12, rtol=0)
