"""One validator for files, teach and zero (contract §6), on real files.

A file is accepted only if teach and zero could have produced it, and the store never writes
a file that it would refuse to load. The oracle of "could have produced" is the state
machine itself: the stored points are fed back through ``teach`` (and the zero through
``zero``) of a fresh :class:`TrackerHoming` with the file's parameters, which must accept
them and give the same frame — an implementation independent of the validator.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.calibration import TRACKER, make_calibration
from support.strategies import BaseFrame, base_frames
from tracker_homing.contract.calibration import Calibration, CalibrationState, Homing
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import Quaternion
from tracker_homing.core.homing import Proposal, TrackerHoming
from tracker_homing.core.samples import Sample
from tracker_homing.io.calibration_store import (
    CalibrationError,
    load_calibration,
    save_calibration,
)

PARAMS = HomingParams(avg_samples=4)
FILE_SETTINGS = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def _window(position: Any, q_wxyz: Any, n: int) -> list[Sample]:
    """``n`` identical samples at p_b [m], q_b,tr (w, x, y, z)."""
    x, y, z = (float(v) for v in position)
    w, qx, qy, qz = (float(v) for v in q_wxyz)
    return [Sample((x, y, z), (w, qx, qy, qz)) for _ in range(n)]


def _taught(frame: BaseFrame, points_c: list[Any], params: HomingParams) -> Calibration:
    """Teach P1, P2, P3 (given in F_c) through the state machine; the saved calibration."""
    r_bc = Rotation.from_matrix(frame.r_bc)
    th = TrackerHoming(params)
    now = 0.0
    for i, p_c in enumerate(points_c):
        p_b = np.asarray(frame.origin) + r_bc.apply(np.asarray(p_c))
        q = Rotation.from_rotvec([0.1 * i, -0.2, 0.3 * i]) * r_bc
        x, y, z, w = q.as_quat()
        assert th.start_teach(now) is None
        finished = None
        for s in _window(p_b, (w, x, y, z), params.avg_samples):
            now += 0.01
            _pose, finished = th.feed(s, now)
        if i < 2:
            assert finished is not None and not isinstance(finished, Proposal) and finished.ok
    assert isinstance(finished, Proposal), finished
    th.accept(finished)
    return Calibration(
        prefix="tracker",
        tracker=TRACKER,
        saved_at=None,
        parameters=params,
        homing=th.state.homing,
        zero=th.state.zero,
    ).model_copy(update={"saved_at": make_calibration().saved_at})


def could_have_been_taught(calibration: Calibration) -> bool:
    """Replays the file's points through teach with the homing's parameters, then its zero
    through zero with the file's (as after a restart with those)."""
    params = calibration.parameters
    homing, zero = calibration.homing, calibration.zero
    assert homing is None or isinstance(homing, Homing)  # the strategy makes three-point ones
    th = TrackerHoming(params if homing is None else homing.parameters)
    now = 0.0

    def run(samples: list[Sample]) -> Any:
        nonlocal now
        finished = None
        for s in samples:
            now += 1e-5  # a whole window within avg_timeout_s, whatever its size
            _pose, finished = th.feed(s, now)
        return finished

    if homing is not None:
        taught_under = homing.parameters
        for w in (homing.p1, homing.p2, homing.p3):
            if (
                w.spread_mm > taught_under.max_spread_mm
                or w.spread_deg > taught_under.max_spread_deg
            ):
                return False
            assert th.start_teach(now, samples=w.samples) is None
            finished = run(_window(w.position.as_tuple(), w.orientation.wxyz(), w.samples))
            if finished is None or (not isinstance(finished, Proposal) and not finished.ok):
                return False
        assert isinstance(finished, Proposal)
        taught = finished.state.homing
        assert taught is not None
        if not np.allclose(taught.r_bc, homing.r_bc, atol=1e-6):
            return False
        for field in ("p1_p2_m", "p1_p3_m", "angle_deg"):
            if not math.isclose(
                getattr(taught.quality, field), getattr(homing.quality, field), abs_tol=1e-6
            ):
                return False
        th.accept(finished)
        th.params = params
    if zero is not None:
        if zero.spread_mm > params.max_spread_mm or zero.spread_deg > params.max_spread_deg:
            return False
        if (zero.frame == "homed") != (homing is not None):
            return False
        # The raw pose at which this zero would have been taken.
        r_zero = Rotation.from_quat(_xyzw(zero.orientation))
        if homing is None:
            p_b, r_b = np.array(zero.position.as_tuple()), r_zero
        else:
            r_bc = Rotation.from_matrix(np.array(homing.r_bc))
            p_b = np.array(homing.p1.position.as_tuple()) + r_bc.apply(zero.position.as_tuple())
            r_b = r_bc * r_zero
        if not np.all(np.abs(p_b) <= 1e7):
            return False
        x, y, z, w = r_b.as_quat()
        assert th.start_zero(now, samples=zero.samples) is None
        finished = run(_window(p_b, (w, x, y, z), zero.samples))
        if not isinstance(finished, Proposal):
            return False
        got = finished.state.zero
        assert got is not None
        if not np.allclose(got.position.as_tuple(), zero.position.as_tuple(), atol=1e-6):
            return False
    return True


def _xyzw(q: Quaternion) -> list[float]:
    return [q.x, q.y, q.z, q.w]


# --- what the old checker accepted and teach refuses ------------------------------------


def _doc() -> dict[str, Any]:
    return make_calibration(1).model_dump(mode="json")


def _write(path: Path, doc: Any) -> None:
    path.write_text(json.dumps(doc, indent=2))


def _replace(doc: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    *parents, last = dotted.split(".")
    node = doc
    for key in parents:
        node = node[key]
    node[last] = value
    return doc


def _near_p1(doc: dict[str, Any], offset: tuple[float, float, float], point: str) -> dict[str, Any]:
    p1 = doc["homing"]["p1"]["position"]
    doc["homing"][point]["position"] = {k: p1[k] + o for k, o in zip("xyz", offset, strict=True)}
    return doc


REFUSED: dict[str, Any] = {
    "NaN as a string": lambda d: _replace(d, "homing.p1.spread_mm", "NaN"),
    "Infinity as a string": lambda d: _replace(d, "zero.position.x", "Infinity"),
    "number as a string": lambda d: _replace(d, "homing.p2.position.y", "2.5"),
    "boolean as a count": lambda d: _replace(d, "homing.p1.samples", True),
    "float as a count": lambda d: _replace(d, "zero.samples", 3.0),
    "P2 1 µm from P1": lambda d: _near_p1(d, (1e-6, 0.0, 0.0), "p2"),
    "P3 1 µm from P1": lambda d: _near_p1(d, (0.0, 0.0, 1e-6), "p3"),
    "negative quality": lambda d: _replace(d, "homing.quality.p1_p2_m", -0.5),
    "huge quality": lambda d: _replace(d, "homing.quality.p1_p3_m", 1e300),
    "quality not the points'": lambda d: _replace(d, "homing.quality.angle_deg", 45.0),
    "zero offset 9e8 m": lambda d: _replace(d, "zero.position.x", 9e8),
    "zero quaternion of norm 1.0001": lambda d: _replace(
        d, "zero.orientation", {"x": 0.0, "y": 0.0, "z": 0.70717748, "w": 0.70717748}
    ),
    "spread beyond the limit": lambda d: _replace(d, "homing.p3.spread_mm", 50.0),
    "rms above the peak": lambda d: _replace(d, "homing.p3.rms_mm", 1.0),
    "another prefix": lambda d: _replace(d, "prefix", "cellB"),
    "no samples": lambda d: _replace(d, "zero.samples", 0),
}


def test_p3_a_thousandth_of_a_degree_off_the_x_axis_is_refused(tmp_path: Path) -> None:
    doc = _doc()
    p1 = np.array([doc["homing"]["p1"]["position"][k] for k in "xyz"])
    p2 = np.array([doc["homing"]["p2"]["position"][k] for k in "xyz"])
    axis = (p2 - p1) / np.linalg.norm(p2 - p1)
    normal = np.cross(axis, [0.3, 0.5, 0.7])
    normal /= np.linalg.norm(normal)
    p3 = p1 + 0.5 * (axis + math.radians(0.001) * normal)
    doc["homing"]["p3"]["position"] = dict(zip("xyz", map(float, p3), strict=True))
    path = tmp_path / "vive1.json"
    _write(path, doc)
    with pytest.raises(CalibrationError, match="collinear"):
        load_calibration(path, TRACKER)


@pytest.mark.parametrize("case", list(REFUSED))
def test_files_teach_or_zero_could_not_have_made_are_refused(case: str, tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    doc = REFUSED[case](_doc())
    _write(path, doc)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path, TRACKER)
    assert info.value.code == "invalid_file"
    assert str(path) in info.value.message


def test_duplicate_keys_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    text = json.dumps(_doc(), indent=2).replace(
        '"tracker": "vive1",', '"tracker": "vive1", "tracker": "vive1",', 1
    )
    path.write_text(text)
    with pytest.raises(CalibrationError, match="appears twice"):
        load_calibration(path, TRACKER)


def test_the_store_refuses_to_write_what_it_would_refuse_to_load(tmp_path: Path) -> None:
    good = make_calibration(1)
    assert good.zero is not None
    bad_q = good.model_copy(
        update={
            "zero": good.zero.model_copy(
                update={"orientation": Quaternion(x=0.0, y=0.0, z=0.70717748, w=0.70717748)}
            )
        }
    )
    far = good.model_copy(
        update={
            "zero": good.zero.model_copy(
                update={"position": good.zero.position.model_copy(update={"x": 1e12})}
            )
        }
    )
    path = tmp_path / "vive1.json"
    for calibration in (bad_q, far):
        with pytest.raises(CalibrationError) as info:
            save_calibration(path, calibration)
        assert info.value.code == "save_failed"
        assert not path.exists()


def test_a_version_1_file_loads(tmp_path: Path) -> None:
    doc = _doc()
    doc["version"] = 1
    del doc["prefix"]
    for w in (doc["homing"]["p1"], doc["homing"]["p2"], doc["homing"]["p3"], doc["zero"]):
        del w["rms_mm"], w["rms_deg"]
    path = tmp_path / "vive1.json"
    _write(path, doc)
    loaded = load_calibration(path, TRACKER, "cellA")
    assert loaded.version == 3 and loaded.prefix == "cellA"
    assert isinstance(loaded.homing, Homing) and loaded.homing.parameters == loaded.parameters
    assert loaded.homing.p1.rms_mm == loaded.homing.p1.spread_mm == doc["homing"]["p1"]["spread_mm"]


def test_a_file_of_another_prefix_or_tracker_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "vive1.json"
    save_calibration(path, make_calibration(1, prefix="cellA"))
    assert load_calibration(path, TRACKER, "cellA").prefix == "cellA"
    with pytest.raises(CalibrationError, match="belongs to prefix 'cellA', not 'cellB'"):
        load_calibration(path, TRACKER, "cellB")
    with pytest.raises(CalibrationError, match="belongs to tracker 'vive1', not 'vive2'"):
        load_calibration(path, "vive2", "cellA")


# --- properties ---------------------------------------------------------------------------

GEOMETRIES = st.tuples(
    st.floats(0.05, 2.0),  # |P1P2| [m]
    st.floats(10.0, 170.0),  # angle of P3 from the X axis [deg]
    st.floats(0.05, 2.0),  # |P1P3| [m]
)


@FILE_SETTINGS
@given(frame=base_frames(), geometry=GEOMETRIES)
def test_every_file_the_store_writes_loads(
    frame: BaseFrame, geometry: tuple[float, float, float], tmp_path: Path
) -> None:
    d12, angle, d13 = geometry
    a = math.radians(angle)
    p3 = (d13 * math.cos(a), d13 * math.sin(a), 0.0)
    calibration = _taught(frame, [(0.0, 0.0, 0.0), (d12, 0.0, 0.0), p3], PARAMS)
    path = tmp_path / "vive1.json"
    save_calibration(path, calibration)
    assert load_calibration(path, TRACKER) == calibration
    assert could_have_been_taught(calibration)


LEAVES = [
    "homing.p1.position.x",
    "homing.p2.position.y",
    "homing.p3.position.z",
    "homing.p2.orientation.w",
    "homing.p1.spread_mm",
    "homing.p3.rms_deg",
    "homing.r_bc",
    "homing.quality.angle_deg",
    "zero.position.x",
    "zero.orientation.z",
    "zero.samples",
    "zero.spread_deg",
    "zero.frame",
    "parameters.min_point_distance_m",
    "parameters.max_spread_mm",
    "homing.parameters.min_point_distance_m",
    "homing.parameters.max_spread_mm",
    "homing.parameters.min_axis_angle_deg",
    "saved_at",
]
VALUES = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.floats(-1e-3, 1e-3),
    st.integers(-10, 10**6),
    st.booleans(),
    st.none(),
    st.sampled_from(["NaN", "1.0", "raw", "homed", "2025-12-14T09:30:00Z", ""]),
    st.lists(st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3), min_size=3, max_size=3),
)


# Changes of which many keep the file one teach and zero could have made, so that the oracle
# sees accepted files too (about half of the examples), not only refusals.
BENIGN = st.one_of(
    st.tuples(st.sampled_from(["zero.position.x", "zero.position.z"]), st.floats(-5.0, 5.0)),
    st.tuples(st.just("homing.p1.spread_mm"), st.floats(0.2, 6.0)),
    st.tuples(st.just("zero.samples"), st.integers(1, 100_000)),
    st.tuples(st.just("parameters.max_spread_mm"), st.floats(0.01, 100.0)),
    st.tuples(st.just("parameters.min_axis_angle_deg"), st.floats(0.1, 89.0)),
    st.tuples(st.just("parameters.min_point_distance_m"), st.floats(0.001, 1.0)),
    st.tuples(
        st.just("saved_at"), st.sampled_from(["2030-01-01T00:00:00Z", "2020-02-29T12:00:00+01:00"])
    ),
)


@FILE_SETTINGS
@given(
    changes=st.lists(
        st.one_of(st.tuples(st.sampled_from(LEAVES), VALUES), BENIGN), min_size=1, max_size=3
    )
)
def test_every_file_the_loader_accepts_could_have_been_made_by_teach_and_zero(
    changes: list[tuple[str, Any]], tmp_path: Path
) -> None:
    doc = _doc()
    for leaf, value in changes:
        _replace(doc, leaf, value)
    path = tmp_path / "vive1.json"
    _write(path, doc)
    try:
        loaded = load_calibration(path, TRACKER)
    except CalibrationError as exc:
        assert exc.code == "invalid_file"
        return
    assert could_have_been_taught(loaded), doc
    # ... and it is one the store writes back unchanged.
    save_calibration(tmp_path / "again.json", loaded)
    assert load_calibration(tmp_path / "again.json", TRACKER) == loaded


def test_an_empty_state_loads_and_is_trivially_teachable(tmp_path: Path) -> None:
    calibration = make_calibration(1, homing=False, zero=False)
    path = tmp_path / "vive1.json"
    save_calibration(path, calibration)
    loaded = load_calibration(path, TRACKER)
    assert CalibrationState(homing=loaded.homing, zero=loaded.zero) == CalibrationState()
    assert could_have_been_taught(loaded)
