"""A TrackerHoming driven in tests (no network, no files): a known hidden base frame.

A :class:`World` holds R_bc and P1 (built with scipy), turns known F_c poses into raw F_b
samples, and the homed outputs must give back those F_c poses. :func:`still` makes
antithetic noise (every perturbation is followed by its opposite), so a window's mean is
exactly the noiseless pose and its spread figures are known in closed form
(:func:`expected_spread`). :class:`Cell` feeds a machine with an injected clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from scipy.spatial.transform import Rotation

from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import CommandFailure, CommandResult
from tracker_homing.core.homing import OutputPose, Proposal, TrackerHoming
from tracker_homing.core.samples import Sample

from .strategies import BaseFrame

FloatArray = npt.NDArray[np.float64]
Finished = CommandResult | Proposal | None
Point = Sequence[float] | FloatArray  # a position [m]

EXACT = 1e-9
DT = 0.004  # s between samples (250 Hz)
N = 6  # avg_samples in most tests (even: antithetic noise comes in pairs)

# Teach points in F_c [m]: P1 at the origin, P2 on +X, P3 on the +Y side but not on the Y axis.
P1_C = (0.0, 0.0, 0.0)
P2_C = (0.8, 0.0, 0.0)
P3_C = (0.3, 0.5, 0.0)
# The tracker's orientation in F_c at each point (any orientation is allowed).
R_P1 = Rotation.from_euler("ZYX", [30.0, -20.0, 10.0], degrees=True)
R_P2 = Rotation.from_euler("ZYX", [-100.0, 45.0, 170.0], degrees=True)
R_P3 = Rotation.from_euler("ZYX", [5.0, 80.0, -60.0], degrees=True)

# Poses in F_c at which the outputs are checked (away from gimbal lock and the ±180° cut).
PROBES: list[tuple[tuple[float, float, float], Rotation]] = [
    ((0.0, 0.0, 0.0), Rotation.identity()),
    ((0.1, 0.2, 0.3), Rotation.from_euler("ZYX", [10.0, 20.0, 30.0], degrees=True)),
    ((-1.5, 2.25, -0.75), Rotation.from_euler("ZYX", [-135.0, -60.0, 95.0], degrees=True)),
    ((3.0, -0.4, 1.1), Rotation.from_rotvec([0.3, -2.0, 1.2])),
]


def wxyz(r: Rotation) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a scipy rotation (scipy's order is x, y, z, w)."""
    x, y, z, w = (float(v) for v in r.as_quat())
    return (w, x, y, z)


def rotation_of(q: Sequence[float]) -> Rotation:
    """scipy rotation of a quaternion (w, x, y, z)."""
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def vec(p: Point) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


@dataclass(frozen=True)
class World:
    """The hidden truth: F_c seen from F_b (rotation R_bc, origin P1 in F_b [m])."""

    r_bc: Rotation
    origin: FloatArray

    @classmethod
    def of(cls, frame: BaseFrame) -> World:
        return cls(Rotation.from_matrix(frame.r_bc), np.asarray(frame.origin, dtype=np.float64))

    def raw(
        self,
        p_c: Point,
        r_c: Rotation,
        seq: int | None = None,
        stamp: float | None = None,
    ) -> Sample:
        """The raw sample (p_b, q_b,tr) of the tracker at pose (p_c, R_c,tr) in F_c."""
        p_b = self.origin + self.r_bc.apply(np.asarray(p_c, dtype=np.float64))
        return Sample(vec(p_b), wxyz(self.r_bc * r_c), stamp, seq)

    def homed(self, sample: Sample) -> tuple[FloatArray, Rotation]:
        """The F_c pose (p_c, R_c,tr) of a raw sample, by the contract §3 formula."""
        p_c = self.r_bc.inv().apply(np.asarray(sample.position) - self.origin)
        return p_c, self.r_bc.inv() * rotation_of(sample.orientation)


WORLD = World(
    Rotation.from_euler("ZYX", [70.0, -25.0, 140.0], degrees=True), np.array([1.2, -0.7, 2.3])
)
# The same room after a base station was moved.
MOVED = World(
    Rotation.from_euler("ZYX", [-40.0, 10.0, -5.0], degrees=True), np.array([-0.3, 2.0, 0.4])
)


def still(
    world: World,
    p_c: Point,
    r_c: Rotation,
    n: int = N,
    noise_m: float = 0.0,
    noise_rad: float = 0.0,
    seed: int = 0,
    flip: bool = False,
) -> list[Sample]:
    """``n`` samples of a tracker held still at (p_c, R_c,tr), with antithetic noise.

    Sample 2k gets (+d_k, R·exp(+w_k)) and sample 2k+1 gets (−d_k, R·exp(−w_k)), so the mean
    position is p_c and the chordal mean is R_c,tr exactly. ``flip`` negates every other
    quaternion (the same rotation).
    """
    rng = np.random.default_rng(seed)
    out: list[Sample] = []
    for k in range(n):
        if k % 2 == 0:
            d = rng.normal(size=3) * noise_m
            w = rng.normal(size=3) * noise_rad
        sign = 1.0 if k % 2 == 0 else -1.0
        p = np.asarray(p_c, dtype=np.float64) + sign * d
        s = world.raw(p, r_c * Rotation.from_rotvec(sign * w))
        if flip and k % 2 == 1:
            s = Sample(s.position, (-s.orientation[0], -s.orientation[1], -s.orientation[2],
                                    -s.orientation[3]))  # fmt: skip
        out.append(s)
    return out


def expected_spread(n: int, noise_m: float, noise_rad: float, seed: int) -> dict[str, float]:
    """The spreads of :func:`still`'s window computed from its draws: the peak (``spread_*``)
    and RMS (``rms_*``) distance [mm] and angle [deg] of its samples to their mean."""
    rng = np.random.default_rng(seed)
    d2: list[float] = []
    w2: list[float] = []
    for k in range(n):
        if k % 2 == 0:
            d = rng.normal(size=3) * noise_m
            w = rng.normal(size=3) * noise_rad
        d2.append(float(d @ d))
        w2.append(float(w @ w))
    return {
        "spread_mm": math.sqrt(max(d2)) * 1000.0,
        "spread_deg": math.degrees(math.sqrt(max(w2))),
        "rms_mm": math.sqrt(sum(d2) / n) * 1000.0,
        "rms_deg": math.degrees(math.sqrt(sum(w2) / n)),
    }


def assert_spread(result: dict[str, Any], expected: dict[str, float]) -> None:
    """The four spread figures of a result equal the expected ones."""
    for key, value in expected.items():
        assert result[key] == pytest.approx(value, abs=1e-9), key


class Cell:
    """A TrackerHoming driven by an injected clock that advances ``DT`` per sample."""

    def __init__(self, params: HomingParams | None = None) -> None:
        self.th = TrackerHoming(params or HomingParams(avg_samples=N))
        self.now = 100.0

    def feed(self, sample: Sample) -> tuple[OutputPose, Finished]:
        self.now += DT
        return self.th.feed(sample, self.now)

    def window(self, samples: Sequence[Sample]) -> CommandResult | Proposal:
        """Feeds a window; only its last sample may finish the command."""
        for s in samples[:-1]:
            pose, finished = self.feed(s)
            assert finished is None
            assert pose.waiting_for_avg
        _pose, finished = self.feed(samples[-1])
        assert finished is not None
        assert not self.th.waiting_for_avg
        return finished

    def teach(self, samples: Sequence[Sample], n: int | None = None) -> CommandResult | Proposal:
        assert self.th.start_teach(self.now, samples=n) is None
        assert self.th.waiting_for_avg
        return self.window(samples)

    def zero(self, samples: Sequence[Sample], n: int | None = None) -> CommandResult | Proposal:
        assert self.th.start_zero(self.now, samples=n) is None
        return self.window(samples)

    def ok(self, finished: CommandResult | Proposal) -> CommandResult:
        """The ok result of a finished command, accepting a proposal as a successful save would."""
        result = self.th.accept(finished) if isinstance(finished, Proposal) else finished
        assert result.ok, result.model_dump(mode="json")
        return result

    def home(
        self, world: World = WORLD, noise_m: float = 0.0, noise_rad: float = 0.0
    ) -> CommandResult:
        """Teaches P1, P2, P3 of ``world`` and accepts the homing."""
        for p, r in ((P1_C, R_P1), (P2_C, R_P2)):
            result = self.teach(still(world, p, r, noise_m=noise_m, noise_rad=noise_rad))
            assert isinstance(result, CommandResult)
            assert result.ok, result.model_dump(mode="json")
        proposal = self.teach(still(world, P3_C, R_P3, noise_m=noise_m, noise_rad=noise_rad))
        assert isinstance(proposal, Proposal)
        return self.ok(proposal)

    def out(self, sample: Sample) -> OutputPose:
        pose, finished = self.feed(sample)
        assert finished is None
        return pose


def error_of(finished: Finished, code: str) -> CommandFailure:
    assert isinstance(finished, CommandFailure), finished
    assert not finished.ok
    assert finished.error == code, finished.model_dump(mode="json")
    assert finished.message
    return finished


def assert_output_pose(pose: OutputPose, p: Point, r: Rotation, tol: float = EXACT) -> None:
    """The outputs equal position ``p`` [m] and rotation ``r``: rotmat, quaternion, Euler."""
    np.testing.assert_allclose(pose.position, p, atol=tol, rtol=0)
    np.testing.assert_allclose(np.array(pose.rotmat), r.as_matrix(), atol=tol, rtol=0)
    assert_quat(pose.orientation, r, tol)
    np.testing.assert_allclose(pose.zyx_deg, r.as_euler("ZYX", degrees=True), atol=1e-6, rtol=0)


def assert_quat(q: Sequence[float], r: Rotation, tol: float = EXACT) -> None:
    """``q`` is the unit quaternion of ``r`` with w ≥ 0 (either sign when w = 0)."""
    assert q[0] >= 0.0
    ref = np.array(wxyz(r))
    if np.linalg.norm(ref + np.asarray(q)) < np.linalg.norm(ref - np.asarray(q)):
        assert ref[0] <= tol  # the sign may only differ when w is 0
        ref = -ref
    np.testing.assert_allclose(q, ref, atol=tol, rtol=0)


def assert_raw(pose: OutputPose, sample: Sample) -> None:
    """The outputs are the raw pose itself (no homing, no zero)."""
    assert pose.frame == "raw"
    assert_output_pose(pose, sample.position, rotation_of(sample.orientation))


def assert_flags(th: TrackerHoming, order: int, home: bool, zero: bool, waiting: bool) -> None:
    assert th.teach_point_order == order
    assert th.home_done is home
    assert th.zero_done is zero
    assert th.waiting_for_avg is waiting


def snapshot(cell: Cell) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    """Outputs for the probes (fed through the cell; no command may be running)."""
    outs: list[tuple[tuple[float, ...], tuple[float, ...]]] = []
    for p, r in PROBES:
        pose = cell.out(WORLD.raw(p, r))
        outs.append((pose.position, pose.orientation))
    return outs
