"""The feeders' pure rules (tracker_homing.core.feeds) against scipy and openvr's own structures.

Expected values come from scipy.spatial.transform: R_up = Rx(+90°) (Y up to Z up), and the
HmdMatrix34 row-major [R | p] read as a scipy rotation and a translation.
"""

from __future__ import annotations

import math

import numpy as np
import openvr
import orjson
import pytest
from scipy.spatial.transform import Rotation

from tracker_homing.core.feeds import (
    hmd34_pose,
    mocap_pose,
    parse_mapping,
    raw_sample,
    to_z_up,
)
from tracker_homing.core.samples import Sample
from tracker_homing.wire.raw_json import parse_raw

R_UP = Rotation.from_euler("x", 90.0, degrees=True)  # the stated rule: +Y becomes +Z
RANDOM_POSES = 500


def _wxyz(r: Rotation) -> tuple[float, float, float, float]:
    x, y, z, w = r.as_quat()
    return (float(w), float(x), float(y), float(z))


def _rotation(q: tuple[float, float, float, float]) -> Rotation:
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w])


def _angle(a: Rotation, b: Rotation) -> float:
    return float((a.inv() * b).magnitude())


def test_y_up_axes_turn_to_z_up() -> None:
    """The source's +Y is +Z out, its +Z is −Y, its +X stays +X."""
    identity = (1.0, 0.0, 0.0, 0.0)
    assert to_z_up((0.0, 1.0, 0.0), identity, "y")[0] == pytest.approx((0.0, 0.0, 1.0))
    assert to_z_up((0.0, 0.0, 1.0), identity, "y")[0] == pytest.approx((0.0, -1.0, 0.0))
    assert to_z_up((1.0, 0.0, 0.0), identity, "y")[0] == pytest.approx((1.0, 0.0, 0.0))
    p, q = (0.1, -2.0, 3.5), _wxyz(Rotation.from_rotvec([0.3, -1.0, 2.0]))
    assert to_z_up(p, q, "z") == (p, q)


@pytest.mark.parametrize("seed", [1, 2])
def test_y_up_poses_equal_scipy(seed: int) -> None:
    """p' = R_up p and R' = R_up R, to 1e-12, on random poses."""
    rng = np.random.default_rng(seed)
    rotations = Rotation.random(RANDOM_POSES, random_state=seed)
    for i in range(RANDOM_POSES):
        p = tuple(float(v) for v in rng.uniform(-5.0, 5.0, 3))
        position, orientation = to_z_up(p, _wxyz(rotations[i]), "y")  # type: ignore[arg-type]
        assert np.allclose(position, R_UP.apply(p), atol=1e-12, rtol=0.0)
        assert _angle(_rotation(orientation), R_UP * rotations[i]) < 1e-12
        assert orientation[0] >= 0.0


def test_homing_does_not_depend_on_the_up_rule() -> None:
    """Relative poses (what homing uses) are the same whatever the base frame: the rule only
    turns F_b."""
    a, b = (0.2, 0.5, -0.1), (1.0, 0.1, 0.3)
    qa, qb = _wxyz(Rotation.from_rotvec([0.1, 0.2, 0.3])), _wxyz(Rotation.from_rotvec([1, 0, 0]))
    for up in ("y", "z"):
        (pa, ra), (pb, rb) = to_z_up(a, qa, up), to_z_up(b, qb, up)
        relative = _rotation(ra).inv().apply(np.subtract(pb, pa))
        assert np.allclose(relative, _rotation(qa).inv().apply(np.subtract(b, a)), atol=1e-12)
        assert _angle(_rotation(ra).inv() * _rotation(rb), _rotation(qa).inv() * _rotation(qb)) < (
            1e-12
        )


def test_mocap_pose_passes_metres_and_drops_what_is_no_pose() -> None:
    """Metres pass unscaled; a non-finite number or a quaternion off unit norm is no sample."""
    q = _wxyz(Rotation.from_rotvec([0.0, 0.0, 0.7]))
    pose = mocap_pose((1.25, -0.5, 2.0), q, "z")
    assert pose is not None
    assert pose[0] == (1.25, -0.5, 2.0)
    assert _angle(_rotation(pose[1]), _rotation(q)) < 1e-12
    assert mocap_pose((math.nan, 0.0, 0.0), q, "z") is None
    assert mocap_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), "z") is None  # an occluded body
    assert mocap_pose((0.0, 0.0, 0.0), (1.01, 0.0, 0.0, 0.0), "z") is None
    assert mocap_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, math.inf), "y") is None


def _hmd34(r: Rotation, p: np.ndarray) -> openvr.HmdMatrix34_t:
    """openvr's own structure for [R | p] (float32, as SteamVR fills it)."""
    matrix = openvr.HmdMatrix34_t()
    block = np.hstack([r.as_matrix(), p.reshape(3, 1)])
    for i in range(3):
        for j in range(4):
            matrix.m[i][j] = float(block[i, j])
    return matrix


def _read_back(matrix: openvr.HmdMatrix34_t) -> tuple[Rotation, np.ndarray]:
    """scipy's reading of the float32 values the structure holds (row-major 3×4)."""
    block = np.array([[matrix.m[i][j] for j in range(4)] for i in range(3)], dtype=np.float64)
    return Rotation.from_matrix(block[:, :3]), block[:, 3]


@pytest.mark.parametrize("up", ["y", "z"])
def test_hmd34_pose_equals_scipy_on_random_poses(up: str) -> None:
    """HmdMatrix34_t → Z-up pose equals scipy to 1e-9 on random poses (both from the same
    float32 numbers the structure holds)."""
    rng = np.random.default_rng(7)
    rotations = Rotation.random(RANDOM_POSES, random_state=8)
    worst_m = worst_rad = 0.0
    for i in range(RANDOM_POSES):
        matrix = _hmd34(rotations[i], rng.uniform(-4.0, 4.0, 3))
        pose = hmd34_pose(matrix.m, up)  # type: ignore[arg-type]
        assert pose is not None
        r_read, p_read = _read_back(matrix)
        turn = R_UP if up == "y" else Rotation.identity()
        worst_m = max(worst_m, float(np.max(np.abs(np.subtract(pose[0], turn.apply(p_read))))))
        worst_rad = max(worst_rad, _angle(_rotation(pose[1]), turn * r_read))
    assert worst_m < 1e-9
    assert worst_rad < 1e-9


def test_hmd34_pose_refuses_a_block_that_is_no_rotation() -> None:
    """A scaled or non-finite 3×3 block is no sample."""
    matrix = _hmd34(Rotation.from_rotvec([0.2, 0.0, 0.0]), np.zeros(3))
    matrix.m[0][0] *= 1.01
    assert hmd34_pose(matrix.m) is None
    matrix = _hmd34(Rotation.identity(), np.zeros(3))
    matrix.m[1][3] = math.nan
    assert hmd34_pose(matrix.m) is None
    matrix = _hmd34(Rotation.identity(), np.zeros(3))
    matrix.m[2][2] = -1.0  # a reflection
    assert hmd34_pose(matrix.m) is None


def test_raw_sample_is_what_the_service_accepts() -> None:
    """The document parses as a raw sample with the same pose, stamp and seq."""
    q = _wxyz(Rotation.from_rotvec([0.3, 0.2, -0.1]))
    doc = raw_sample((0.1, 0.2, 0.3), q, 1765700000.125, 17)
    sample = parse_raw(orjson.dumps(doc))
    assert isinstance(sample, Sample)
    assert sample.position == (0.1, 0.2, 0.3)
    assert sample.stamp == 1765700000.125 and sample.seq == 17
    assert _angle(_rotation(sample.orientation), _rotation(q)) < 1e-12


def test_parse_mapping() -> None:
    assert parse_mapping(["tool=vive1", "a=b=ref1"], "--body") == {"tool": "vive1", "a=b": "ref1"}
    for entries, words in [
        (["tool"], "is not NAME=ID"),
        (["=vive1"], "is not NAME=ID"),
        (["tool=bad id"], "'tool=bad id'"),
        (["tool=vive1", "tool=ref1"], "'tool' is given twice"),
        (["a=vive1", "b=vive1"], "tracker 'vive1' is given twice"),
        ([], "at least one"),
    ]:
        with pytest.raises(ValueError, match=words):
            parse_mapping(entries, "--body")
