"""A reference tracker fixed to the cell: its drift and the base-frame change (docs/trust-maths.md).

REF's averaged raw pose (p_b [m], R_b,ref) is stored when a homing completes. A later
averaged pose of the same, unmoved REF differs only because F_b moved: the rigid change
``T = T_now · T_stored⁻¹`` maps a cell point's old F_b coordinates x_b to its new ones
``R_T x_b + t_T``. Carrying the homing through T keeps homed poses in F_c.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from .rotations import FloatArray, Quat, Vec3, angles_to_deg, chordal_mean, quat_to_matrix


class ReferencePose(NamedTuple):
    """An averaged raw pose of REF: ``position`` p_b [m] (3,), ``rotation`` R_b,ref (3, 3)."""

    position: FloatArray
    rotation: FloatArray


class BaseChange(NamedTuple):
    """The rigid change T of F_b: new F_b coordinates = ``rotation`` @ old + ``translation`` [m]."""

    rotation: FloatArray
    translation: FloatArray


def drift(stored: ReferencePose, now: ReferencePose) -> tuple[float, float]:
    """``(drift_mm, drift_deg)``: distance between REF's two mean positions in F_b [mm] and the
    angle between its two orientations [deg] (atan2 form: accurate near 0 and 180 deg)."""
    distance_mm = float(np.linalg.norm(now.position - stored.position)) * 1000.0
    angle_deg = float(angles_to_deg(now.rotation[None], stored.rotation)[0])
    return distance_mm, angle_deg


def base_change(stored: ReferencePose, now: ReferencePose) -> BaseChange:
    """T = T_now · T_stored⁻¹: ``R_T = R_now R_storedᵀ``, ``t_T = p_now − R_T p_stored``."""
    r_t = now.rotation @ stored.rotation.T
    return BaseChange(rotation=r_t, translation=now.position - r_t @ stored.position)


def carry_point(p_b: FloatArray, change: BaseChange) -> FloatArray:
    """A cell point's F_b position [m] after the change: ``R_T p_b + t_T``."""
    carried: FloatArray = change.rotation @ p_b + change.translation
    return carried


def compensated_homing(
    r_bc: FloatArray, p1: FloatArray, change: BaseChange
) -> tuple[FloatArray, FloatArray]:
    """The homing ``(R_bc, P1)`` carried through the change: ``(R_T R_bc, R_T P1 + t_T)``.

    Raw samples of the moved base homed with it give the homed poses that the unmoved
    base's samples gave with ``(R_bc, P1)``.
    """
    r_bc_moved: FloatArray = change.rotation @ r_bc
    return r_bc_moved, carry_point(p1, change)


class RollingPose:
    """Mean of REF's last ``capacity`` raw poses, O(1) per sample.

    Running sums of the positions and of the rotation matrices over a ring buffer; each
    ``capacity`` additions the sums are recomputed exactly (``math.fsum``) from the buffer, so
    rounding never accumulates over more than 2·capacity updates. The chordal mean (SVD) is
    taken only in :meth:`mean`.
    """

    __slots__ = ("_buffer", "_capacity", "_next", "_since_resum", "_sums")

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"a rolling mean needs a capacity of at least 1, not {capacity}")
        self._capacity = capacity
        self._buffer: list[tuple[float, ...]] = []
        self._next = 0
        self._since_resum = 0
        self._sums = [0.0] * 12

    @property
    def capacity(self) -> int:
        """The number of samples averaged when the buffer is full."""
        return self._capacity

    @property
    def count(self) -> int:
        """The number of samples in the mean (at most ``capacity``)."""
        return len(self._buffer)

    def add(self, position: Vec3, orientation: Quat) -> None:
        """Add a raw sample: p_b [m] and a unit quaternion q_b,ref (w, x, y, z)."""
        r = quat_to_matrix(orientation)
        entry = (position[0], position[1], position[2], *r[0], *r[1], *r[2])
        if len(self._buffer) < self._capacity:
            self._buffer.append(entry)
            self._sums = [s + e for s, e in zip(self._sums, entry, strict=True)]
        else:
            old = self._buffer[self._next]
            self._buffer[self._next] = entry
            self._next = (self._next + 1) % self._capacity
            self._sums = [s + e - o for s, e, o in zip(self._sums, entry, old, strict=True)]
        self._since_resum += 1
        if self._since_resum >= self._capacity:
            self._sums = [math.fsum(column) for column in zip(*self._buffer, strict=True)]
            self._since_resum = 0

    def clear(self) -> None:
        """Forget every sample (e.g. when REF was lost, so no stale sample enters the mean)."""
        self._buffer.clear()
        self._next = 0
        self._since_resum = 0
        self._sums = [0.0] * 12

    def mean(self) -> ReferencePose | None:
        """Mean position and chordal-mean rotation of the buffered samples; None when empty."""
        n = len(self._buffer)
        if n == 0:
            return None
        position = np.array(self._sums[:3]) / n
        # The chordal mean of one matrix (the sum) is its projection onto SO(3).
        rotation = chordal_mean(np.array(self._sums[3:]).reshape(1, 3, 3))
        return ReferencePose(position=position, rotation=rotation)


ReferenceMode = Literal["watch", "compensate"]
ReferenceState = Literal["not_recorded", "ok", "drifted", "lost"]


@dataclass(frozen=True)
class ReferenceReading:
    """REF as the adapter sees it now: its rolling mean over ``samples`` samples (None until
    it has a full window) and whether it is lost (no sample for loss_timeout_s)."""

    mean: ReferencePose | None
    samples: int
    lost: bool


@dataclass(frozen=True)
class ReferenceVerdict:
    """What REF says about F_b: the state, the drift, the change to apply, frame validity."""

    state: ReferenceState
    drift_mm: float | None
    drift_deg: float | None
    change: BaseChange | None
    """The correction in force (compensate mode), None otherwise."""
    frame_valid: bool


RELEASE_FRACTION = 0.5
"""The drift state's hysteresis (contract §9): it enters ``drifted`` when either drift reaches
its limit and leaves it only once both are below this fraction of their limits (3 mm and
0.5 deg by default: back to ``ok`` below 1.5 mm and 0.25 deg), so REF's noise about a drift at
the limit cannot make the state, the frame validity and the status flap."""


def beyond_limits(drift_mm: float, drift_deg: float, limit_mm: float, limit_deg: float) -> bool:
    """Whether a drift reaches either limit (the rule that enters ``drifted`` and refuses a
    point with ``reference_moved``)."""
    return drift_mm >= limit_mm or drift_deg >= limit_deg


class ReferenceWatch:
    """Turns REF's readings into a verdict (contract §9), one reading at a time.

    The state enters ``drifted`` when a drift reaches its limit and leaves it only once both
    drifts are below ``RELEASE_FRACTION`` of their limits (hysteresis); a lost REF keeps it.
    ``watch``: while drifted the frame is not valid (until REF is back below the release
    thresholds, or the tracker is homed again, which stores a new REF pose); a lost REF keeps
    the last validity, there is no evidence.
    ``compensate``: the measured change T = T_now · T_stored⁻¹ is applied whatever its size;
    the frame stays valid while REF is tracked and turns invalid when it is lost (the last
    correction stays in force).
    """

    def __init__(self, mode: ReferenceMode, limit_mm: float, limit_deg: float) -> None:
        self.mode: ReferenceMode = mode
        self.limit_mm = limit_mm
        self.limit_deg = limit_deg
        self._verdict = ReferenceVerdict("not_recorded", None, None, None, True)
        self._drifted = False
        self._judged: ReferencePose | None = None

    @property
    def verdict(self) -> ReferenceVerdict:
        """The last verdict."""
        return self._verdict

    def reset(self) -> ReferenceVerdict:
        """No reference pose in force (no homing, or one taught without REF)."""
        self._verdict = ReferenceVerdict("not_recorded", None, None, None, True)
        self._drifted = False
        self._judged = None
        return self._verdict

    def judge(self, stored: ReferencePose | None, reading: ReferenceReading) -> ReferenceVerdict:
        """The verdict for REF's pose at homing ``stored`` and its reading now.

        A ``stored`` pose other than the last one judged (a new homing) starts afresh.
        """
        if stored is None:
            return self.reset()
        if not _same_pose(stored, self._judged):
            self.reset()
            self._judged = stored
        last = self._verdict
        if reading.lost or reading.mean is None:
            valid = last.frame_valid if self.mode == "watch" else False
            verdict = ReferenceVerdict("lost", last.drift_mm, last.drift_deg, last.change, valid)
        else:
            drift_mm, drift_deg = drift(stored, reading.mean)
            if self._drifted:
                released = RELEASE_FRACTION
                self._drifted = not (
                    drift_mm < released * self.limit_mm and drift_deg < released * self.limit_deg
                )
            else:
                self._drifted = beyond_limits(drift_mm, drift_deg, self.limit_mm, self.limit_deg)
            state: ReferenceState = "drifted" if self._drifted else "ok"
            if self.mode == "compensate":
                change = base_change(stored, reading.mean)
                verdict = ReferenceVerdict(state, drift_mm, drift_deg, change, True)
            else:
                verdict = ReferenceVerdict(state, drift_mm, drift_deg, None, not self._drifted)
        self._verdict = verdict
        return verdict


def _same_pose(a: ReferencePose, b: ReferencePose | None) -> bool:
    return (
        b is not None
        and np.array_equal(a.position, b.position)
        and np.array_equal(a.rotation, b.rotation)
    )
