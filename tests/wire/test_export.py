"""Exports of the taught frame (contract §10): every format read back with scipy's own reading
of its convention rebuilds the transform to 1e-9, on random frames and next to gimbal lock.

Each reader below parses the text as the receiving system would and builds the 4×4 transform
with scipy (KUKA ABC: intrinsic ZYX; FANUC WPR and URDF rpy: extrinsic xyz; ABB: scalar-first
quaternion in mm; tf2: x y z qx qy qz qw), never with the code under test.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.strategies import PROPERTY_SETTINGS
from tracker_homing.wire.export import EXPORT_FORMATS, FramePose, export_frame

FloatArray = np.ndarray
EXACT = 1e-9

NUMBER = r"[-+0-9.eE]+|nan|inf"


def numbers(text: str) -> list[float]:
    return [float(v) for v in re.findall(NUMBER, text)]


def transform(rotation: Rotation, translation_m: list[float]) -> FloatArray:
    out = np.eye(4)
    out[:3, :3] = rotation.as_matrix()
    out[:3, 3] = translation_m
    return out


def read_matrix(text: str) -> FloatArray:
    rows = [numbers(line) for line in text.splitlines()]
    assert len(rows) == 4 and all(len(r) == 4 for r in rows)
    return np.array(rows)


def read_xyz_quat(text: str) -> FloatArray:
    x, y, z, qx, qy, qz, qw = numbers(text)
    assert qw >= 0.0
    return transform(Rotation.from_quat([qx, qy, qz, qw]), [x, y, z])


def read_kuka(text: str) -> FloatArray:
    match = re.fullmatch(r"\{X (\S+), Y (\S+), Z (\S+), A (\S+), B (\S+), C (\S+)\}", text)
    assert match is not None, text
    x, y, z, a, b, c = (float(v) for v in match.groups())
    return transform(
        Rotation.from_euler("ZYX", [a, b, c], degrees=True), [x / 1e3, y / 1e3, z / 1e3]
    )


def read_abb(text: str) -> FloatArray:
    match = re.fullmatch(
        r'\[FALSE, TRUE, "", \[\[(.+)\], \[(.+)\]\], \[\[0, 0, 0\], \[1, 0, 0, 0\]\]\]', text
    )
    assert match is not None, text
    x, y, z = (float(v) for v in match.group(1).split(","))
    q1, q2, q3, q4 = (float(v) for v in match.group(2).split(","))
    assert q1 >= 0.0
    return transform(Rotation.from_quat([q2, q3, q4, q1]), [x / 1e3, y / 1e3, z / 1e3])


def read_fanuc(text: str) -> FloatArray:
    match = re.fullmatch(r"X (\S+) Y (\S+) Z (\S+) W (\S+) P (\S+) R (\S+)", text)
    assert match is not None, text
    x, y, z, w, p, r = (float(v) for v in match.groups())
    return transform(
        Rotation.from_euler("xyz", [w, p, r], degrees=True), [x / 1e3, y / 1e3, z / 1e3]
    )


def read_urdf(text: str) -> FloatArray:
    match = re.fullmatch(r'<origin xyz="(\S+) (\S+) (\S+)" rpy="(\S+) (\S+) (\S+)"/>', text)
    assert match is not None, text
    x, y, z, roll, pitch, yaw = (float(v) for v in match.groups())
    return transform(Rotation.from_euler("xyz", [roll, pitch, yaw]), [x, y, z])


def read_tf2(text: str) -> FloatArray:
    args = text.split()
    named = dict(zip(args[::2], args[1::2], strict=True))
    assert named["--frame-id"] == "tracker_base" and named["--child-frame-id"] == "cell"
    q = [float(named[k]) for k in ("--qx", "--qy", "--qz", "--qw")]
    return transform(Rotation.from_quat(q), [float(named[k]) for k in ("--x", "--y", "--z")])


def read_json(text: str) -> FloatArray:
    doc = json.loads(text)
    assert (doc["parent"], doc["child"]) == ("tracker_base", "cell")
    r = doc["rotation"]
    t = doc["translation"]
    from_quat = transform(
        Rotation.from_quat([r["x"], r["y"], r["z"], r["w"]]), [t["x"], t["y"], t["z"]]
    )
    np.testing.assert_allclose(np.array(doc["matrix"]), from_quat, atol=EXACT)
    return from_quat


READERS: dict[str, Callable[[str], FloatArray]] = {
    "matrix": read_matrix,
    "xyz-quat": read_xyz_quat,
    "kuka": read_kuka,
    "abb": read_abb,
    "fanuc": read_fanuc,
    "urdf": read_urdf,
    "tf2": read_tf2,
    "json": read_json,
}


def frame_of(rotation: Rotation, translation_m: FloatArray) -> FramePose:
    r = rotation.as_matrix()
    return FramePose(
        tuple(tuple(float(v) for v in row) for row in r),  # type: ignore[arg-type]
        tuple(float(v) for v in translation_m),  # type: ignore[arg-type]
        "tracker_base",
        "cell",
    )


def test_every_format_has_a_reader() -> None:
    assert set(READERS) == set(EXPORT_FORMATS)


translations = st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3).map(np.array)
rotations = (
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(Rotation.from_quat)
)
# Next to gimbal lock: the middle ZYX angle within 1e-7 deg of ±90.
near_lock = st.tuples(
    st.floats(-179.0, 179.0),
    st.sampled_from([-90.0, 90.0]),
    st.floats(-1e-7, 1e-7),
    st.floats(-179.0, 179.0),
).map(
    lambda a: Rotation.from_euler(
        "ZYX", [a[0], a[1] - np.sign(a[1]) * abs(a[2]), a[3]], degrees=True
    )
)


@pytest.mark.parametrize("fmt", EXPORT_FORMATS)
@PROPERTY_SETTINGS
@given(rotation=st.one_of(rotations, near_lock), translation=translations, inverse=st.booleans())
def test_a_format_read_back_rebuilds_the_frame(
    fmt: str, rotation: Rotation, translation: FloatArray, inverse: bool
) -> None:
    frame = frame_of(rotation, translation)
    expected = transform(rotation, list(translation))
    if inverse:
        frame = frame.inverse()
        assert (frame.parent, frame.child) == ("cell", "tracker_base")
        expected = np.linalg.inv(expected)
        frame = FramePose(frame.rotation, frame.translation, "tracker_base", "cell")
    got = READERS[fmt](export_frame(frame, fmt))  # type: ignore[arg-type]
    np.testing.assert_allclose(got, expected, atol=EXACT)


@pytest.mark.parametrize("fmt", EXPORT_FORMATS)
@pytest.mark.parametrize("middle", [90.0, -90.0])
def test_exactly_at_gimbal_lock(fmt: str, middle: float) -> None:
    rotation = Rotation.from_euler("ZYX", [30.0, middle, 0.0], degrees=True)
    frame = frame_of(rotation, np.array([0.5, -0.25, 1.0]))
    got = READERS[fmt](export_frame(frame, fmt))  # type: ignore[arg-type]
    np.testing.assert_allclose(got, transform(rotation, [0.5, -0.25, 1.0]), atol=EXACT)


def test_a_worked_example() -> None:
    """The frame of the docs' example: F_c turned 90° about Z, its origin at (1, 2, 0.5) m."""
    exact = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))  # Rz(90°), written exactly
    frame = FramePose(exact, (1.0, 2.0, 0.5), "tracker_base", "cell")
    assert export_frame(frame, "kuka") == "{X 1000.0, Y 2000.0, Z 500.0, A 90.0, B 0.0, C 0.0}"
    assert export_frame(frame, "fanuc") == "X 1000.0 Y 2000.0 Z 500.0 W 0.0 P 0.0 R 90.0"
    text = export_frame(frame.inverse(), "xyz-quat").split()
    np.testing.assert_allclose(
        [float(v) for v in text],
        [-2.0, 1.0, -0.5, 0.0, 0.0, -np.sqrt(0.5), np.sqrt(0.5)],
        atol=EXACT,
    )


def test_the_docs_show_what_the_code_prints() -> None:
    """docs/export.md: each format's block is the export of its worked example's frame."""
    text = (Path(__file__).parents[2] / "docs" / "export.md").read_text()
    blocks = dict(re.findall(r"^### (\S+)\n.*?```text\n(.*?)\n```", text, flags=re.M | re.S))
    rotation = Rotation.from_euler("ZYX", [30.0, 10.0, -5.0], degrees=True)
    frame = frame_of(rotation, np.array([1.25, -0.5, 0.75]))
    assert set(blocks) == {*EXPORT_FORMATS, "--inverse"}
    for fmt in EXPORT_FORMATS:
        assert blocks[fmt] == export_frame(frame, fmt), fmt
    assert blocks["--inverse"] == export_frame(frame.inverse(), "xyz-quat")
