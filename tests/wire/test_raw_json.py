"""Raw-sample validation (contract §5): :func:`parse_raw` accepts good samples, names every reject.

Rotations are checked against scipy.spatial.transform (the independent reference).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from tracker_homing.core.samples import REJECT_REASONS, Sample
from tracker_homing.wire.raw_json import MAX_PAYLOAD_BYTES, parse_raw

IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
POSITION = {"x": 0.1, "y": -0.2, "z": 1.3}


def encode(doc: Any) -> bytes:
    """JSON bytes of ``doc`` (Python's json writes NaN/Infinity literals for non-finite floats)."""
    return json.dumps(doc).encode()


def sample(**fields: Any) -> dict[str, Any]:
    """A valid quaternion sample with ``fields`` replaced (a value of ``...`` removes the field)."""
    doc: dict[str, Any] = {"position": dict(POSITION), "orientation": dict(IDENTITY)}
    doc.update(fields)
    return {k: v for k, v in doc.items() if v is not ...}


def accepted(payload: bytes) -> Sample:
    result = parse_raw(payload)
    assert isinstance(result, Sample), result
    return result


def rejected(payload: bytes) -> str:
    result = parse_raw(payload)
    assert isinstance(result, str), "accepted a bad sample"
    assert result in REJECT_REASONS
    return result


def rotation_of(q: tuple[float, float, float, float]) -> Rotation:
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w])


def assert_same_rotation(q: tuple[float, float, float, float], r: Rotation) -> None:
    assert math.sqrt(sum(c * c for c in q)) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(rotation_of(q).as_matrix(), r.as_matrix(), atol=1e-12)


# --- accepted --------------------------------------------------------------------------------


def test_quaternion_sample_spec_example() -> None:
    payload = (
        b'{"position": {"x": 0.1, "y": 0.2, "z": 0.3},'
        b' "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},'
        b' "stamp": 1765700000.125, "seq": 17}'
    )
    s = accepted(payload)
    assert s.position == (0.1, 0.2, 0.3)
    assert s.orientation == (1.0, 0.0, 0.0, 0.0)
    assert s.stamp == 1765700000.125
    assert s.seq == 17


def test_stamp_and_seq_are_optional() -> None:
    s = accepted(encode(sample()))
    assert s.stamp is None and s.seq is None
    s = accepted(encode(sample(stamp=None, seq=None)))
    assert s.stamp is None and s.seq is None
    s = accepted(encode(sample(stamp=12, seq=0)))
    assert s.stamp == 12.0 and type(s.stamp) is float and s.seq == 0
    assert accepted(encode(sample(seq=2**63 - 1))).seq == 2**63 - 1


def test_integers_and_extra_fields_are_accepted() -> None:
    doc = sample(position={"x": 1, "y": -2, "z": 0}, frame_id="lighthouse")
    doc["orientation"] = {"x": 0, "y": 0, "z": 0, "w": 1}
    s = accepted(encode(doc))
    assert s.position == (1.0, -2.0, 0.0)
    assert all(type(c) is float for c in s.position + s.orientation)


@pytest.mark.parametrize("seed", range(20))
def test_quaternion_is_normalised(seed: int) -> None:
    r = Rotation.random(random_state=seed)
    x, y, z, w = r.as_quat()
    scale = 1.0 + (seed - 10) * 9e-5  # norms 0.9991 … 1.0008, inside the 1e-3 tolerance
    doc = sample(orientation={"x": x * scale, "y": y * scale, "z": z * scale, "w": w * scale})
    s = accepted(encode(doc))
    assert_same_rotation(s.orientation, r)
    np.testing.assert_allclose(s.orientation, np.array([w, x, y, z]), atol=1e-12)


@pytest.mark.parametrize("seed", range(30))
def test_rotmat_is_converted_to_the_same_rotation(seed: int) -> None:
    r = Rotation.random(random_state=seed)
    s = accepted(encode(sample(orientation=..., rotmat=r.as_matrix().tolist(), seq=seed)))
    assert_same_rotation(s.orientation, r)
    assert s.orientation[0] >= 0.0
    assert s.seq == seed


@pytest.mark.parametrize(
    "r",
    [
        Rotation.identity(),
        Rotation.from_euler("x", 180, degrees=True),
        Rotation.from_euler("y", 180, degrees=True),
        Rotation.from_euler("z", 180, degrees=True),
        Rotation.from_rotvec([math.pi / math.sqrt(2), math.pi / math.sqrt(2), 0.0]),
        Rotation.from_euler("ZYX", [10, 90, 0], degrees=True),
    ],
)
def test_rotmat_corner_cases(r: Rotation) -> None:
    """Half turns (trace −1) and gimbal lock take the other branches of the conversion."""
    s = accepted(encode(sample(orientation=..., rotmat=r.as_matrix().tolist())))
    assert_same_rotation(s.orientation, r)


def test_rotmat_slightly_off_within_tolerance_is_accepted() -> None:
    r = Rotation.from_euler("ZYX", [30, 20, 10], degrees=True)
    m = r.as_matrix() + 2e-4 * np.array([[1, -1, 0], [0, 1, 1], [-1, 0, 1]])
    s = accepted(encode(sample(orientation=..., rotmat=m.tolist())))
    assert math.sqrt(sum(c * c for c in s.orientation)) == pytest.approx(1.0, abs=1e-12)
    angle = (rotation_of(s.orientation) * r.inv()).magnitude()
    assert angle < 1e-3


# --- rejected --------------------------------------------------------------------------------


def test_too_large() -> None:
    payload = encode(sample())
    padded = payload + b" " * (MAX_PAYLOAD_BYTES - len(payload))
    assert len(padded) == MAX_PAYLOAD_BYTES
    accepted(padded)
    assert rejected(padded + b" ") == "too_large"
    assert parse_raw(payload, max_bytes=10) == "too_large"


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"{",
        b"hello",
        b'{"position": {"x": 1, "y": 2, "z": 3},}',
        b"\xff\xfe\x00",
        b'{"position": "\\ud800"}',  # a lone surrogate: not valid UTF-8 JSON
        '{"position": {"x": 1}}'.encode("utf-16"),  # JSON, but not UTF-8
        b"[" * 40_000,  # nesting deeper than any parser's limit
        b"{NaN}",  # a non-finite literal inside otherwise broken JSON
    ],
)
def test_not_json(payload: bytes) -> None:
    assert rejected(payload) == "not_json"


_Q = '"orientation": {"x": 0, "y": 0, "z": 0, "w": 1}'
_P = '"position": {"x": 0, "y": 0, "z": 0}'
# Documents with one number replaced by the literal V.
NON_FINITE_PLACES = {
    "position": '{"position": {"x": 0, "y": V, "z": 0}, ' + _Q + "}",
    "orientation": "{" + _P + ', "orientation": {"x": 0, "y": 0, "z": V, "w": 1}}',
    "rotmat": "{" + _P + ', "rotmat": [[1, 0, 0], [0, V, 0], [0, 0, 1]]}',
    "stamp": "{" + _P + ", " + _Q + ', "stamp": V}',
}


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1" * 400])
@pytest.mark.parametrize("where", list(NON_FINITE_PLACES))
def test_non_finite(literal: str, where: str) -> None:
    text = NON_FINITE_PLACES[where].replace("V", literal)
    assert rejected(text.encode()) == "non_finite"
    control = NON_FINITE_PLACES[where].replace("V", "1" if where == "rotmat" else "0")
    assert isinstance(parse_raw(control.encode()), Sample)


@pytest.mark.parametrize("doc", [[], [1, 2, 3], 1.5, 3, "sample", None, True])
def test_not_object(doc: Any) -> None:
    assert rejected(encode(doc)) == "not_object"


@pytest.mark.parametrize(
    "position",
    [
        ...,  # missing
        None,
        {"x": 0.1, "y": 0.2},
        {"x": 0.1, "y": 0.2, "zz": 0.3},
        {"x": "0.1", "y": 0.2, "z": 0.3},
        {"x": True, "y": 0.2, "z": 0.3},
        {"x": 0.1, "y": None, "z": 0.3},
        {"x": [0.1], "y": 0.2, "z": 0.3},
        [0.1, 0.2, 0.3],
        "0.1 0.2 0.3",
        1.0,
    ],
)
def test_bad_position(position: Any) -> None:
    assert rejected(encode(sample(position=position))) == "bad_position"


@pytest.mark.parametrize(
    "fields",
    [
        {"orientation": ...},  # neither
        {"rotmat": np.eye(3).tolist()},  # both
        {"orientation": [0.0, 0.0, 0.0, 1.0]},
        {"orientation": {"x": 0.0, "y": 0.0, "z": 0.0}},
        {"orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": "1"}},
        {"orientation": {"x": False, "y": 0.0, "z": 0.0, "w": 1.0}},
        {"orientation": "identity"},
        {"orientation": ..., "rotmat": [[1, 0, 0], [0, 1, 0]]},  # 2x3
        {"orientation": ..., "rotmat": [[1, 0], [0, 1], [0, 0]]},  # 3x2
        {"orientation": ..., "rotmat": [1, 0, 0, 0, 1, 0, 0, 0, 1]},  # flat
        {"orientation": ..., "rotmat": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]},  # 3x4
        {"orientation": ..., "rotmat": [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]]},  # 4x3
        {"orientation": ..., "rotmat": [[1, 0, 0], [0, 1, 0], [0, 0, "1"]]},
        {"orientation": ..., "rotmat": [[True, 0, 0], [0, 1, 0], [0, 0, 1]]},
        {"orientation": ..., "rotmat": [[1, 0, 0], [0, 1, 0], 1]},
        {"orientation": ..., "rotmat": {"r00": 1}},
    ],
)
def test_bad_orientation(fields: dict[str, Any]) -> None:
    assert rejected(encode(sample(**fields))) == "bad_orientation"


@pytest.mark.parametrize(
    "q",
    [
        (0.0, 0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0, 1.01),
        (0.0, 0.0, 0.0, 0.99),
        (0.5, 0.5, 0.5, math.sqrt(1.0011**2 - 0.75)),  # norm 1.0011
        (1.0, 1.0, 1.0, 1.0),
    ],
)
def test_bad_quaternion_norm(q: tuple[float, float, float, float]) -> None:
    x, y, z, w = q
    doc = sample(orientation={"x": x, "y": y, "z": z, "w": w})
    assert rejected(encode(doc)) == "bad_quaternion_norm"


def test_quaternion_norm_tolerance_edge() -> None:
    for w in (1.0009, 0.9991, -1.0009):
        assert accepted(encode(sample(orientation={"x": 0, "y": 0, "z": 0, "w": w})))


@pytest.mark.parametrize(
    "matrix",
    [
        1.01 * np.eye(3),  # scaled
        0.99 * Rotation.from_euler("z", 40, degrees=True).as_matrix(),
        np.diag([1.0, 1.0, -1.0]),  # a reflection, det −1
        -Rotation.from_euler("ZYX", [20, 30, 40], degrees=True).as_matrix(),  # det −1
        np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),  # a swap, det −1
        np.array([[1.0, 0.01, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),  # a shear
        np.zeros((3, 3)),
    ],
)
def test_not_rotation(matrix: Any) -> None:
    doc = sample(orientation=..., rotmat=np.asarray(matrix).tolist())
    assert rejected(encode(doc)) == "not_rotation"


@pytest.mark.parametrize("stamp", ["1765700000.125", True, False, [1.0], {"s": 1}])
def test_bad_stamp(stamp: Any) -> None:
    assert rejected(encode(sample(stamp=stamp))) == "bad_stamp"


# Today's time (2026-12-20) in milliseconds, microseconds and nanoseconds, float and int.
@pytest.mark.parametrize(
    "stamp", [1.7982e12, 1798200000000, 1.7982e15, 1798200000000000000, -1.7982e12, 1e11]
)
def test_stamp_not_in_seconds(stamp: Any) -> None:
    assert rejected(encode(sample(stamp=stamp))) == "stamp_not_seconds"


@pytest.mark.parametrize("stamp", [1.7982e9, 1798200000, 0.0, 99999999999.0])
def test_stamp_in_seconds(stamp: Any) -> None:
    result = parse_raw(encode(sample(stamp=stamp)))
    assert isinstance(result, Sample)
    assert result.stamp == float(stamp)


@pytest.mark.parametrize("seq", [-1, 1.0, 17.5, True, False, "17", [17], 2**63])
def test_bad_seq(seq: Any) -> None:
    assert rejected(encode(sample(seq=seq))) == "bad_seq"


# --- never raises ----------------------------------------------------------------------------


def check_result(result: Sample | str) -> None:
    """Any result is a reason from the list, or a sample with a finite pose and unit quaternion."""
    if isinstance(result, str):
        assert result in REJECT_REASONS
        return
    assert isinstance(result, Sample)
    assert len(result.position) == 3 and all(type(c) is float for c in result.position)
    assert all(math.isfinite(c) for c in result.position)
    assert len(result.orientation) == 4 and all(math.isfinite(c) for c in result.orientation)
    assert math.sqrt(sum(c * c for c in result.orientation)) == pytest.approx(1.0, abs=1e-12)
    assert result.stamp is None or (type(result.stamp) is float and math.isfinite(result.stamp))
    assert result.seq is None or (type(result.seq) is int and 0 <= result.seq < 2**63)


KEYS = st.sampled_from(["position", "orientation", "rotmat", "stamp", "seq", "x", "y", "z", "w"])
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(),  # includes NaN and ±inf, written as literals by json.dumps
    st.text(max_size=5),
)
JSONISH = st.recursive(
    SCALARS,
    lambda children: st.one_of(
        st.lists(children, max_size=4),
        st.dictionaries(st.one_of(KEYS, st.text(max_size=3)), children, max_size=5),
    ),
    max_leaves=20,
)
NUMBERS = st.one_of(st.floats(-2.0, 2.0), st.integers(-2, 2), SCALARS)


@st.composite
def near_samples(draw: st.DrawFn) -> dict[str, Any]:
    """Sample-shaped documents, mostly well formed, with random numbers (many get accepted)."""
    doc: dict[str, Any] = {
        "position": {k: draw(NUMBERS) for k in "xyz"},
    }
    if draw(st.booleans()):
        doc["orientation"] = {k: draw(NUMBERS) for k in "xyzw"}
    else:
        doc["rotmat"] = [[draw(NUMBERS) for _ in range(3)] for _ in range(3)]
    if draw(st.booleans()):
        doc["stamp"] = draw(NUMBERS)
    if draw(st.booleans()):
        doc["seq"] = draw(st.one_of(st.integers(-5, 2**64), SCALARS))
    return doc


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=300))
def test_any_bytes_never_raise(payload: bytes) -> None:
    check_result(parse_raw(payload))


@settings(max_examples=500, deadline=None)
@given(JSONISH)
def test_any_json_never_raises(doc: Any) -> None:
    check_result(parse_raw(encode(doc)))


@settings(max_examples=500, deadline=None)
@given(near_samples())
def test_sample_shaped_documents_never_raise(doc: dict[str, Any]) -> None:
    check_result(parse_raw(encode(doc)))


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(*[st.floats(-1e3, 1e3)] * 3),
    st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: sum(c * c for c in q) > 0.01),
    st.booleans(),
)
def test_valid_poses_round_trip(
    position: tuple[float, float, float],
    q: tuple[float, float, float, float],
    as_matrix: bool,
) -> None:
    n = math.sqrt(sum(c * c for c in q))
    w, x, y, z = (c / n for c in q)
    r = Rotation.from_quat([x, y, z, w])
    doc: dict[str, Any] = {"position": dict(zip("xyz", position, strict=True))}
    if as_matrix:
        doc["rotmat"] = r.as_matrix().tolist()
    else:
        doc["orientation"] = {"x": x, "y": y, "z": z, "w": w}
    s = accepted(encode(doc))
    check_result(s)
    assert s.position == position
    np.testing.assert_allclose(rotation_of(s.orientation).as_matrix(), r.as_matrix(), atol=1e-12)
