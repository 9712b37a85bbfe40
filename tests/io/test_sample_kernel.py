"""The native kernel against the Python one, its reference (issue 23).

For every payload (the fuzz corpus of the robustness suite, valid samples, and hand-picked
edge cases of the JSON readers and the float writers), under tracker states from raw to
homed, zeroed and compensated: the same reject reason, or byte-identical ``homed`` JSON and
the same output pose and raw sample. The Python side is the real path: ``parse_raw``, then
``TrackerHoming.feed`` with the stamp defaulted as ``TrackerCore.sample`` does, then
``encode_pose``. Skipped when the extension is not installed (``make native``).
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.cells import MOVED, WORLD, Cell, N, still
from support.fuzz import ANY_JSON, MAX_PAYLOAD_BYTES, mutated_samples, valid_samples
from support.strategies import unit_quaternions
from tracker_homing.contract.params import HomingParams
from tracker_homing.core.homing import OutputPose
from tracker_homing.core.reference import BaseChange
from tracker_homing.io.sample_kernel import KERNEL_MODULE, HomedSample, NativeHoming
from tracker_homing.wire.pose_json import encode_pose
from tracker_homing.wire.raw_json import parse_raw

native_module = pytest.importorskip(KERNEL_MODULE, reason="the native kernel is not built")

TRACKER = "vive1"
WALL = 1_766_000_000.25
BATCH = 25
EXAMPLES = 400  # x BATCH payloads: 10,000

CORPUS = st.one_of(
    st.binary(max_size=600),
    ANY_JSON.map(lambda d: json.dumps(d).encode()),
    valid_samples().map(lambda d: json.dumps(d).encode()),
    mutated_samples(),
)
"""The fuzz corpus (support.fuzz.RAW_PAYLOADS) less its 4 KiB random blobs, which cost most of
its drawing time and are all ``too_large`` or ``not_json`` (tested on their own below)."""


def _raw() -> Cell:
    return Cell()


def _taught_one() -> Cell:
    cell = Cell()
    assert cell.th.start_teach(cell.now) is None
    cell.window(still(WORLD, (0.0, 0.0, 0.0), Rotation.identity()))
    return cell


def _homed() -> Cell:
    cell = Cell()
    cell.home()
    return cell


def _homed_zeroed_invalid() -> Cell:
    cell = Cell(HomingParams(avg_samples=N, zero_after_home=True))
    cell.home()
    cell.th.frame_valid = False
    return cell


def _compensated() -> Cell:
    cell = _homed()
    change = MOVED.r_bc.as_matrix() @ WORLD.r_bc.as_matrix().T
    cell.th.compensate(BaseChange(change, np.array([0.3, -2.0, 0.01])))
    return cell


STATES: list[Callable[[], Cell]] = [_raw, _taught_one, _homed, _homed_zeroed_invalid, _compensated]


@pytest.fixture(scope="module")
def cells() -> list[Cell]:
    return [make() for make in STATES]


def _pose_fields(pose: OutputPose) -> tuple[object, ...]:
    return (pose.seq, pose.stamp, pose.position, pose.orientation, pose.rotmat, pose.zyx_deg)


def _homed_fields(homed: HomedSample) -> tuple[object, ...]:
    return (homed.seq, homed.stamp, homed.position, homed.orientation, homed.rotmat, homed.zyx_deg)


def _flat(values: object) -> Iterator[float]:
    if isinstance(values, tuple):
        for v in values:
            yield from _flat(v)
    else:
        assert isinstance(values, int | float)
        yield float(values)


def check_same(
    cell: Cell, payload: bytes, max_bytes: int = MAX_PAYLOAD_BYTES, tracker: str = TRACKER
) -> str:
    """Both kernels on one payload in one state; returns the reason or ``accepted``."""
    th = cell.th
    output = th.output_state()
    assert output is not None
    kernel = NativeHoming(native_module, tracker)
    native = kernel.home(payload, max_bytes, output, th.accepted + 1, WALL)
    parsed_natively = kernel.parse(payload, max_bytes)
    reference = parse_raw(payload, max_bytes)
    if isinstance(reference, str):
        assert native == reference, payload
        assert parsed_natively == reference, payload
        return reference
    assert not isinstance(native, str), (native, payload)
    assert not isinstance(parsed_natively, str)
    raw = (reference.position, reference.orientation, reference.stamp, reference.seq)
    assert parsed_natively == raw, payload
    assert (native.raw_position, native.raw_orientation, native.raw_stamp, native.raw_seq) == raw
    if reference.stamp is None:  # as TrackerCore.sample does
        reference.stamp = WALL
    pose, finished = th.feed(reference, cell.now)
    assert finished is None
    expected = encode_pose(tracker, pose)
    assert native.json == expected, payload
    for got, want in zip(
        _flat(_homed_fields(native)), _flat(_pose_fields(pose)), strict=True
    ):  # byte-identical JSON makes these equal; the 1e-12 of the issue, stated
        assert got == pytest.approx(want, abs=1e-12, rel=1e-12)
    return "accepted"


CORPUS_SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)


@CORPUS_SETTINGS
@given(payloads=st.lists(CORPUS, min_size=BATCH, max_size=BATCH), state=st.integers(0, 4))
def test_the_fuzz_corpus_gives_the_same_reasons_and_bytes(
    cells: list[Cell], payloads: list[bytes], state: int
) -> None:
    for payload in payloads:
        check_same(cells[state], payload)


@settings(CORPUS_SETTINGS, max_examples=EXAMPLES // 5)
@given(docs=st.lists(valid_samples(), min_size=BATCH, max_size=BATCH), state=st.integers(0, 4))
def test_valid_samples_give_byte_identical_homed_json(
    cells: list[Cell], docs: list[dict[str, object]], state: int
) -> None:
    for doc in docs:
        assert check_same(cells[state], json.dumps(doc).encode()) == "accepted"


FLOATS = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False),
    st.floats(-1e7, 1e7),
    st.sampled_from([0.0, -0.0, 1e16, 1e15, 1e-7, 1e-5, 1e-6, 5e-324, 9007199254740993.0]),
)


@settings(max_examples=1000, deadline=None, database=None)
@given(x=FLOATS, stamp=st.floats(-1.2e11, 1.2e11), q=unit_quaternions())
def test_raw_positions_and_stamps_are_written_as_orjson_writes_them(
    cells: list[Cell], x: float, stamp: float, q: tuple[float, float, float, float]
) -> None:
    """In the raw state the output position is the input's: every float formatting case."""
    w, qx, qy, qz = q
    doc = {
        "position": {"x": x, "y": -x, "z": 0.5},
        "orientation": {"w": w, "x": qx, "y": qy, "z": qz},
        "stamp": stamp,
    }
    check_same(cells[0], json.dumps(doc).encode())


def _quat(**position: object) -> bytes:
    body = ",".join(f'"{k}":{v}' for k, v in position.items())
    return ('{"position":{' + body + '},"orientation":{"w":1,"x":0,"y":0,"z":0}}').encode()


GOOD = b'{"position":{"x":1,"y":2,"z":3},"orientation":{"w":1,"x":0,"y":0,"z":0}'
EDGE_CASES = [
    # JSON readers: where orjson (yyjson) and a plain Rust reader differ
    GOOD + b"}",
    GOOD + b',"position":{"x":1e7,"y":0,"z":-0}}',  # a duplicate key: the last wins
    GOOD + b',"seq":18446744073709551615}',  # u64, not below 2**63
    GOOD + b',"seq":18446744073709551616}',  # beyond u64: a float
    GOOD + b',"seq":-0}',  # the integer 0
    GOOD + b',"seq":9223372036854775807}',
    GOOD + b',"seq":-1}',
    GOOD + b',"seq":1.0}',
    GOOD + b',"seq":true}',
    GOOD + b',"stamp":-9223372036854775809}',  # below i64: a float
    GOOD + b',"stamp":1' + b"0" * 400 + b"}",  # an integer beyond the double range
    GOOD + b',"stamp":1e400}',
    GOOD + b',"stamp":-1e400}',
    GOOD + b',"stamp":1e-400}',
    GOOD + b',"stamp":NaN}',
    GOOD + b',"stamp":-NaN}',
    GOOD + b',"stamp":Infinity}',
    GOOD + b',"stamp":-Infinity}',
    GOOD + b',"stamp":-Inf}',
    GOOD + b',"stamp":Na}',
    GOOD + b',"stamp":nan}',
    GOOD + b",NaN:1}",  # NaN where a key is expected
    GOOD + b',"s":"\\ud800"}',  # lone surrogates
    GOOD + b',"s":"\\udc00"}',
    GOOD + b',"s":"\\ud800\\u0041"}',
    GOOD + b',"s":"\\ud83d\\ude00"}',
    GOOD + b',"s":"\xed\xa0\x80"}',  # a surrogate in UTF-8
    GOOD + b',"s":"\xff"}',
    GOOD + b',"s":"\x01"}',
    GOOD + b',"s":"\x7f"}',
    GOOD + b',"s":"\\x"}',
    GOOD + b',"s":"\\u00"}',
    GOOD + b',"\\u0073eq":5}',  # an escaped key
    GOOD + b',"d":' + b"[" * 1023 + b"]" * 1023 + b"}",  # 1024 deep: accepted
    GOOD + b',"d":' + b"[" * 1024 + b"]" * 1024 + b"}",  # 1025 deep: refused
    b"[" * 1025 + b"NaN" + b"]" * 1025,
    b"[" * 1024 + b"NaN" + b"]" * 1024,
    b"\xef\xbb\xbf" + GOOD + b"}",
    b"",
    b" ",
    b"\x0c" + GOOD + b"}",
    GOOD + b"} x",
    GOOD + b",}",
    b"[1,]",
    b"[NaN, \xff]",
    b"01",
    b"-01",
    b"1.",
    b".5",
    b"+1",
    b"-",
    b"[-]",
    b"1e",
    b"1E+5",
    b"null",
    b"[]",
    b'"x"',
    _quat(x="1.5e0000000000000000000001", y="0e999999", z="1e-99999"),
    _quat(x="-0.0", y="-0", z="0.0e0"),
    _quat(x="1e7", y="-1e7", z="10000000.000000002"),
    _quat(x="123456789012345678901234567890", y="0", z="0"),
    _quat(x="true", y="0", z="0"),
    _quat(x="null", y="0", z="0"),
    _quat(x="0", y="0"),
]


@pytest.mark.parametrize("payload", EDGE_CASES, ids=range(len(EDGE_CASES)))
def test_reader_edge_cases_give_the_same_reasons_and_bytes(
    cells: list[Cell], payload: bytes
) -> None:
    for cell in cells:
        check_same(cell, payload)


def test_too_large_counts_the_bytes_before_parsing(cells: list[Cell]) -> None:
    assert check_same(cells[0], GOOD + b"}", max_bytes=len(GOOD)) == "too_large"
    assert check_same(cells[0], GOOD + b"}", max_bytes=len(GOOD) + 1) == "accepted"


def test_payloads_around_the_size_limit_give_the_same_reasons(cells: list[Cell]) -> None:
    """Random blobs and a valid sample padded to the limit and one byte past it."""
    rng = random.Random(23)
    for size in range(MAX_PAYLOAD_BYTES - 2, MAX_PAYLOAD_BYTES + 3):
        assert check_same(cells[0], rng.randbytes(size)) in ("too_large", "not_json")
    padded = GOOD + b"}" + b" " * (MAX_PAYLOAD_BYTES - len(GOOD) - 1)
    assert check_same(cells[2], padded) == "accepted"
    assert check_same(cells[2], padded + b" ") == "too_large"


@pytest.mark.parametrize("tracker", ['a"b\\c\x00\x1f\x08\t\n\x0c\r\x7f', "é\u2028/"])
def test_a_tracker_id_is_escaped_as_orjson_escapes_it(cells: list[Cell], tracker: str) -> None:
    assert check_same(cells[2], GOOD + b"}", tracker=tracker) == "accepted"


def test_a_window_is_left_to_the_python_core() -> None:
    cell = Cell()
    assert cell.th.start_zero(cell.now) is None
    assert cell.th.output_state() is None
    with pytest.raises(RuntimeError):
        cell.th.count_homed_elsewhere()


def test_the_euler_angles_next_to_gimbal_lock_are_the_python_ones(cells: list[Cell]) -> None:
    """beta of ±90 deg within a few ulps: the hypot and atan2 branches of matrix_to_zyx_deg."""
    for beta in (90.0, -90.0, 89.99999999, 90.0 - 1e-10, -89.9999999999):
        for gamma in (0.0, 45.0, -179.9999999, 180.0):
            r = Rotation.from_euler("ZYX", [gamma, beta, 30.0], degrees=True)
            x, y, z, w = r.as_quat()
            doc = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}}
            doc["orientation"] = {"w": w, "x": x, "y": y, "z": z}
            for cell in cells:
                assert check_same(cell, json.dumps(doc).encode()) == "accepted"
            assert math.isfinite(beta)
