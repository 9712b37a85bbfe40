"""Shared hypothesis strategies for rotations, positions, base frames and three-point sets.

Rotation matrices are built with ``scipy.spatial.transform`` (the independent
reference), never with the code under test. Quaternions are ``(w, x, y, z)``
Hamilton like ``tracker_homing.core.rotations``; scipy's order is ``(x, y, z, w)``.
Positions are in metres.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]
QuatTuple = tuple[float, float, float, float]

#: Settings for the property tests: enough examples to find edge cases, cheap on a 2-core CI box.
#: ``TRACKER_HOMING_EXAMPLES=20000 pytest ...`` searches harder (a soak, not for CI).
PROPERTY_SETTINGS = settings(
    max_examples=int(os.environ.get("TRACKER_HOMING_EXAMPLES", "300")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)

#: Half-size [m] of the cube in which random positions are drawn (a large robot cell).
ROOM_M = 10.0


def scipy_rotation(q: QuatTuple) -> Rotation:
    """scipy Rotation of a quaternion ``(w, x, y, z)`` (scipy wants ``(x, y, z, w)``)."""
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w])


def quat_matrix(q: QuatTuple) -> FloatArray:
    """Reference rotation matrix of a quaternion ``(w, x, y, z)``, via scipy."""
    return np.asarray(scipy_rotation(q).as_matrix(), dtype=np.float64)


_unit = st.floats(min_value=0.0, max_value=1.0, allow_nan=False, allow_infinity=False)


@st.composite
def _shoemake_quaternions(draw: st.DrawFn) -> QuatTuple:
    """Uniform unit quaternion from three uniform variates (Shoemake 1992)."""
    u1, u2, u3 = draw(_unit), draw(_unit), draw(_unit)
    a, b = math.sqrt(1.0 - u1), math.sqrt(u1)
    t2, t3 = 2.0 * math.pi * u2, 2.0 * math.pi * u3
    return (b * math.cos(t3), a * math.sin(t2), a * math.cos(t2), b * math.sin(t3))


def _special_quaternions() -> list[QuatTuple]:
    """Identity, 90 and 180 degree turns about the axes: the corner cases of every formula."""
    h = math.sqrt(0.5)
    out: list[QuatTuple] = [(1.0, 0.0, 0.0, 0.0)]
    for axis in range(3):
        for w, s in ((0.0, 1.0), (h, h), (h, -h)):
            v = [0.0, 0.0, 0.0]
            v[axis] = s
            out.append((w, v[0], v[1], v[2]))
    return out


@st.composite
def unit_quaternions(draw: st.DrawFn) -> QuatTuple:
    """Unit quaternion ``(w, x, y, z)``, uniform over rotations, with a random overall sign."""
    q = draw(st.one_of(_shoemake_quaternions(), st.sampled_from(_special_quaternions())))
    if draw(st.booleans()):
        q = (-q[0], -q[1], -q[2], -q[3])
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def rotation_matrices() -> st.SearchStrategy[FloatArray]:
    """Rotation matrices (3, 3) of uniform random rotations."""
    return unit_quaternions().map(quat_matrix)


def coordinates(limit: float = ROOM_M) -> st.SearchStrategy[float]:
    """One coordinate [m] in ``[-limit, limit]``."""
    return st.floats(min_value=-limit, max_value=limit, allow_nan=False, allow_infinity=False)


def positions(limit: float = ROOM_M) -> st.SearchStrategy[FloatArray]:
    """Position (3,) [m] in the cube ``[-limit, limit]^3``."""
    c = coordinates(limit)
    return st.tuples(c, c, c).map(lambda t: np.array(t, dtype=np.float64))


@dataclass(frozen=True)
class BaseFrame:
    """A taught frame F_c seen from F_b.

    ``r_bc``: columns are F_c's axes in F_b; ``origin``: P1, F_c's origin in F_b [m].
    """

    r_bc: FloatArray
    origin: FloatArray


def base_frames(limit: float = ROOM_M) -> st.SearchStrategy[BaseFrame]:
    """Random F_b←F_c: a uniform rotation R_bc and an origin P1 in the room."""
    return st.builds(BaseFrame, r_bc=rotation_matrices(), origin=positions(limit))


@dataclass(frozen=True)
class ThreePoints:
    """Three teach points in F_b [m] built from a known frame, and the figures they must yield.

    ``p2 = p1 + a R_bc e_x`` and ``p3 = p1 + R_bc (b e_x + c e_y)`` with ``a > 0``, ``c > 0``,
    so ``frame_from_points(p1, p2, p3)`` must return ``frame.r_bc``.
    """

    frame: BaseFrame
    p1: FloatArray
    p2: FloatArray
    p3: FloatArray
    p1_p2_m: float
    p1_p3_m: float
    angle_deg: float


@st.composite
def three_point_sets(
    draw: st.DrawFn,
    min_distance_m: float = 0.02,
    min_angle_deg: float = 5.0,
    max_distance_m: float = 5.0,
    limit: float = ROOM_M,
) -> ThreePoints:
    """Three points that define a good frame: |P1P2|, |P1P3| ≥ ``min_distance_m`` (with a 1 %
    margin) and P3 at least ``min_angle_deg`` (plus 0.1 deg) off the X axis, on the +Y side."""
    frame = draw(base_frames(limit))
    lo = min_distance_m * 1.01
    dist = st.floats(min_value=lo, max_value=max_distance_m, allow_nan=False)
    a = draw(dist)
    d13 = draw(dist)
    angle = draw(st.floats(min_value=min_angle_deg + 0.1, max_value=180.0 - min_angle_deg - 0.1))
    b = d13 * math.cos(math.radians(angle))
    c = d13 * math.sin(math.radians(angle))
    p1 = frame.origin
    p2 = p1 + a * frame.r_bc[:, 0]
    p3 = p1 + frame.r_bc @ np.array([b, c, 0.0])
    return ThreePoints(frame, p1, p2, p3, a, d13, angle)


@st.composite
def rotation_windows(
    draw: st.DrawFn, max_size: int = 30, max_spread_deg: float = 60.0
) -> tuple[FloatArray, list[QuatTuple]]:
    """A window of rotations clustered around a random centre, as matrices (N, 3, 3) and as the
    quaternions ``(w, x, y, z)`` they came from (each with a random sign).

    Each rotation is the centre followed by a rotation vector whose components are at most
    ``max_spread_deg`` (so a sample is at most √3·max_spread_deg from the centre).
    """
    centre = scipy_rotation(draw(unit_quaternions()))
    n = draw(st.integers(min_value=1, max_value=max_size))
    s = math.radians(max_spread_deg)
    comp = st.floats(min_value=-s, max_value=s, allow_nan=False)
    rotvecs = draw(st.lists(st.tuples(comp, comp, comp), min_size=n, max_size=n))
    rots = centre * Rotation.from_rotvec(np.array(rotvecs, dtype=np.float64))
    xyzw = np.asarray(rots.as_quat(), dtype=np.float64)
    signs = draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=n, max_size=n))
    quats: list[QuatTuple] = [
        (sg * float(q[3]), sg * float(q[0]), sg * float(q[1]), sg * float(q[2]))
        for sg, q in zip(signs, xyzw, strict=True)
    ]
    matrices = np.asarray(rots.as_matrix(), dtype=np.float64)
    return matrices, quats


def uniform_rotation_windows(min_size: int = 2, max_size: int = 8) -> st.SearchStrategy[FloatArray]:
    """Windows (N, 3, 3) of unrelated uniform rotations (no cluster): the hard cases of a mean."""
    return st.lists(rotation_matrices(), min_size=min_size, max_size=max_size).map(np.stack)
