"""The pure part of the real-tracker feeders (`feed mocap`, `feed openvr`): axes, units, poses.

Every feeder publishes raw samples in a **Z-up, right-handed frame in metres**. A source whose
up axis is Y (OptiTrack Motive's default, SteamVR's standing universe) is turned to Z up by the
rotation R_up = Rx(+90°): ``(x, y, z) -> (x, -z, y)``, so the source's +Y becomes +Z and its +Z
(towards the viewer in a Y-up system) becomes -Y. A pose (p, R) in the source frame becomes
``(R_up p, R_up R)``: the tracker's own axes are kept, only the base frame turns. Homing does not
depend on this (the taught frame F_c is the same for any base frame F_b); it makes the raw
(unhomed) poses read Z up. A Z-up source is passed through unchanged.

Units: libmotioncapture hands out metres for every system (it divides Vicon's, Qualisys' and
NOKOV's millimetres by 1000), and OpenVR's matrices are in metres, so positions pass through
unscaled. No I/O here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from ..contract.keys import check_tracker_id
from ..contract.payloads import quaternion_json, vector_json
from .rotations import Mat3, Quat, Vec3, matrix_to_quat, quat_multiply, quat_normalize

Up = Literal["y", "z"]
UP_AXES: tuple[Up, ...] = ("z", "y")

QUAT_NORM_TOLERANCE = 1e-3
"""A source quaternion whose norm is further than this from 1 is no sample (as the service's
own rule for raw samples)."""

Q_UP: Quat = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)
"""R_up = Rx(+90°) as a quaternion (w, x, y, z): turns a Y-up frame to Z up."""

ROTATION_TOLERANCE = 1e-3
"""An OpenVR 3×3 block further than this (max |RᵀR − I|, |det R − 1|) from a rotation is no
sample."""


def to_z_up(position: Vec3, orientation: Quat, up: Up) -> tuple[Vec3, Quat]:
    """The pose (p [m], q = (w, x, y, z) Hamilton) of a ``up``-up source in the Z-up frame.

    ``up == "y"``: ``p' = R_up p`` and ``q' = q_up ⊗ q`` with R_up = Rx(+90°), whose
    quaternion is (cos 45°, sin 45°, 0, 0); ``up == "z"``: unchanged.
    """
    if up == "z":
        return position, orientation
    x, y, z = position
    return (x, -z, y), quat_normalize(quat_multiply(Q_UP, orientation))


def parse_mapping(entries: Sequence[str], option: str) -> dict[str, str]:
    """``NAME=ID`` entries (a mocap body name or an OpenVR serial to a tracker id).

    Raises ValueError with a sentence that names ``option`` for an entry without ``=``, an
    empty name, an invalid tracker id, or a name or id given twice.
    """
    mapping: dict[str, str] = {}
    ids: set[str] = set()
    for entry in entries:
        name, sep, tracker = entry.rpartition("=")
        if not sep or not name:
            raise ValueError(f"{option}: {entry!r} is not NAME=ID")
        try:
            check_tracker_id(tracker)
        except ValueError as exc:
            raise ValueError(f"{option}: {entry!r}: {exc}") from None
        if name in mapping:
            raise ValueError(f"{option}: {name!r} is given twice")
        if tracker in ids:
            raise ValueError(f"{option}: tracker {tracker!r} is given twice")
        mapping[name] = tracker
        ids.add(tracker)
    if not mapping:
        raise ValueError(f"{option}: give at least one NAME=ID")
    return mapping


def mocap_pose(
    position: Sequence[float], wxyz: Sequence[float], up: Up
) -> tuple[Vec3, Quat] | None:
    """A libmotioncapture body's pose in the Z-up frame, or None when it is no sample.

    ``position`` [m] and ``wxyz`` (w, x, y, z) as the library gives them (float32). A body
    with a non-finite number or a quaternion whose norm is off by more than
    :data:`QUAT_NORM_TOLERANCE` (some systems send zeros for an occluded body) gives None.
    """
    p = (float(position[0]), float(position[1]), float(position[2]))
    q = (float(wxyz[0]), float(wxyz[1]), float(wxyz[2]), float(wxyz[3]))
    if not all(math.isfinite(v) for v in (*p, *q)):
        return None
    if abs(math.sqrt(sum(v * v for v in q)) - 1.0) > QUAT_NORM_TOLERANCE:
        return None
    return to_z_up(p, quat_normalize(q), up)


def hmd34_pose(m: Sequence[Sequence[float]], up: Up = "y") -> tuple[Vec3, Quat] | None:
    """An OpenVR ``HmdMatrix34_t`` (row-major 3×4 ``[R | p]``, metres, Y up) as a Z-up pose.

    ``m[i][j]`` for row i, column j: the 3×3 block R is the device's orientation in the
    tracking universe, column 3 its position [m]. SteamVR's float32 block is a rotation only
    to about 1e-7, so the orientation is the rotation nearest to it (Frobenius norm: U Vᵀ of
    its SVD, as scipy's ``Rotation.from_matrix`` reads it). None when a number is not finite
    or R is not a rotation within :data:`ROTATION_TOLERANCE`.
    """
    rows = [[float(m[i][j]) for j in range(4)] for i in range(3)]
    if not all(math.isfinite(v) for row in rows for v in row):
        return None
    r: Mat3 = (
        (rows[0][0], rows[0][1], rows[0][2]),
        (rows[1][0], rows[1][1], rows[1][2]),
        (rows[2][0], rows[2][1], rows[2][2]),
    )
    if _rotation_error(r) > ROTATION_TOLERANCE:
        return None
    position = (rows[0][3], rows[1][3], rows[2][3])
    u, _, vt = np.linalg.svd(np.array(r, dtype=np.float64))
    return to_z_up(position, matrix_to_quat(u @ vt), up)


def _rotation_error(r: Mat3) -> float:
    """max |RᵀR − I| and |det R − 1| of a 3×3 matrix."""
    worst = 0.0
    for i in range(3):
        for j in range(3):
            dot = sum(r[k][i] * r[k][j] for k in range(3))
            worst = max(worst, abs(dot - (1.0 if i == j else 0.0)))
    det = (
        r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
    )
    return max(worst, abs(det - 1.0))


def raw_sample(position: Vec3, orientation: Quat, stamp: float, seq: int) -> dict[str, Any]:
    """The raw sample document (contract §5) of a pose [m], stamp [UNIX s] and seq."""
    return {
        "position": vector_json(position),
        "orientation": quaternion_json(orientation),
        "stamp": stamp,
        "seq": seq,
    }
