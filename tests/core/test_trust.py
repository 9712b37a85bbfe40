"""Keeping the frame true, in the core (contract §9): uncertainty of a homing, a reference
tracker in watch and compensate mode. No network: the reference's readings are given by a
plain function, as the adapter's rolling mean gives them.

Expected values come from scipy and the known hidden frames of :mod:`support.cells`.
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Literal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.cells import (
    EXACT,
    P1_C,
    P2_C,
    P3_C,
    PROBES,
    R_P1,
    R_P2,
    R_P3,
    WORLD,
    Cell,
    N,
    Point,
    World,
    still,
)
from support.strategies import PROPERTY_SETTINGS, unit_quaternions
from tracker_homing.contract.calibration import Calibration
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import (
    CommandFailure,
    CommandResult,
    ServiceInfo,
    TeachHomedResult,
)
from tracker_homing.core.commands import Request
from tracker_homing.core.homing import Proposal, VerifyTarget
from tracker_homing.core.reference import (
    RELEASE_FRACTION,
    BaseChange,
    ReferencePose,
    ReferenceReading,
    ReferenceWatch,
)
from tracker_homing.core.samples import Sample
from tracker_homing.core.tracker import ReferenceConfig, TrackerCore


class _HeldQuery:
    """Stands for the adapter's held query (the core only hands it back)."""

    def send(self, tracker: str, result: CommandResult) -> None:
        raise AssertionError("the core never sends a reply itself")


HELD_QUERY = _HeldQuery()
SERVICE = ServiceInfo(
    zid="0", host="test", pid=1, started_at=datetime(2026, 1, 1, tzinfo=timezone.utc)
)


def _moved(world: World, change: BaseChange) -> World:
    """The same cell after F_b changed by T: a point at x_b is now at R_T x_b + t_T."""
    r_t = Rotation.from_matrix(change.rotation)
    return World(r_t * world.r_bc, r_t.apply(world.origin) + change.translation)


def _change(q: tuple[float, float, float, float], t: list[float]) -> BaseChange:
    rotation = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    return BaseChange(rotation=rotation, translation=np.array(t))


# --- uncertainty --------------------------------------------------------------------------


def test_a_homing_reports_its_uncertainty() -> None:
    cell = Cell()
    replies = cell.home(noise_m=3e-4, noise_rad=1e-3)
    assert isinstance(replies, TeachHomedResult) and replies.uncertainty is not None
    homing = cell.th.state.homing
    assert homing is not None and homing.uncertainty == replies.uncertainty
    u = replies.uncertainty
    # With antithetic noise of 0.3 mm per axis over N samples, each mean is known to about
    # 0.3 mm / sqrt(N): the origin's 1σ is of that order, and every figure is positive.
    assert 0.01 < u.origin_mm < 1.0 and u.x_axis_deg > 0 and u.point_1m_worst_mm >= u.point_1m_mm


def test_single_sample_windows_have_no_uncertainty() -> None:
    cell = Cell(HomingParams(avg_samples=1))
    for p, r in ((P1_C, R_P1), (P2_C, R_P2)):
        cell.ok(cell.teach(still(cell_world := WORLD, p, r, n=1)))
    proposal = cell.teach(still(cell_world, P3_C, R_P3, n=1))
    assert isinstance(proposal, Proposal) and isinstance(proposal.result, TeachHomedResult)
    assert proposal.result.uncertainty is None


# --- compensation in the state machine ------------------------------------------------------


@PROPERTY_SETTINGS
@given(
    q=unit_quaternions(),
    t=st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
    zero=st.booleans(),
)
def test_compensated_poses_of_a_moved_base_equal_those_of_the_unmoved_one(
    q: tuple[float, float, float, float], t: list[float], zero: bool
) -> None:
    cell = Cell()
    cell.home()
    if zero:
        cell.ok(cell.zero(still(WORLD, P3_C, R_P2)))
    unmoved = [cell.out(WORLD.raw(p, r)) for p, r in PROBES]
    change = _change(q, t)
    cell.th.compensate(change)
    moved = _moved(WORLD, change)
    for (p, r), before in zip(PROBES, unmoved, strict=True):
        after = cell.out(moved.raw(p, r))
        np.testing.assert_allclose(after.position, before.position, atol=EXACT, rtol=0)
        relative = Rotation.from_matrix(np.array(after.rotmat)).inv() * Rotation.from_matrix(
            np.array(before.rotmat)
        )
        assert relative.magnitude() < EXACT


def test_verify_in_compensate_mode_compares_with_the_carried_point() -> None:
    cell = Cell()
    cell.home()
    change = _change((0.9990482, 0.0, 0.0, 0.0436194), [0.02, 0.0, 0.0])  # 5 deg about z, 20 mm
    moved = _moved(WORLD, change)
    cell.th.compensate(change)
    assert cell.th.start_verify(cell.now, VerifyTarget(point=2)) is None
    result = cell.window(still(moved, P2_C, R_P2))
    assert not isinstance(result, Proposal) and result.ok
    assert result.model_dump()["deviation_mm"] < 1e-6
    cell.th.compensate(None)  # without the correction the same point is far off
    assert cell.th.start_verify(cell.now, VerifyTarget(point=2)) is None
    far_result = cell.window(still(moved, P2_C, R_P2))
    assert not isinstance(far_result, Proposal)
    far = far_result.model_dump()
    assert far["deviation_mm"] > 20.0 and far["within_tolerance"] is False


# --- the reference tracker through TrackerCore ----------------------------------------------

REF_C = (0.8, 0.1, 0.0)  # where the reference tracker is fixed, in F_c
R_REF = Rotation.from_euler("ZYX", [20.0, 0.0, 10.0], degrees=True)


class Reference:
    """REF's readings as the adapter would give them: its exact pose in the current world."""

    def __init__(self) -> None:
        self.world = WORLD
        self.lost = False

    def read(self) -> ReferenceReading:
        sample = self.world.raw(REF_C, R_REF)
        pose = ReferencePose(
            np.array(sample.position),
            Rotation.from_quat(
                [
                    sample.orientation[1],
                    sample.orientation[2],
                    sample.orientation[3],
                    sample.orientation[0],
                ]
            ).as_matrix(),
        )
        return ReferenceReading(mean=None if self.lost else pose, samples=N, lost=self.lost)


def _core(mode: str, ref: Reference) -> TrackerCore:
    return TrackerCore(
        "tracker",
        "vive1",
        HomingParams(avg_samples=N),
        loss_timeout_s=1.0,
        calibration_path="x.json",
        service=SERVICE,
        version="test",
        reference=ReferenceConfig("ref1", mode, ref.read),  # type: ignore[arg-type]
    )


def _home(core: TrackerCore, world: World, now: float = 100.0) -> float:
    for p, r in ((P1_C, R_P1), (P2_C, R_P2), (P3_C, R_P3)):
        core.command(Request("teach"), None, now, 0.0)
        for s in still(world, p, r):
            now += 0.004
            _pose, effects = core.sample(s, now, 0.0)
            if effects is not None and effects.save is not None:
                core.saved(None, 0.0)
    assert core.homing.home_done
    return now


def _pose_c(core: TrackerCore, world: World, now: float) -> tuple[np.ndarray, bool]:
    pose, _effects = core.sample(world.raw((0.3, 0.2, 0.1), R_P1), now, 0.0)
    return np.array(pose.position), pose.frame_valid


def test_watch_mode_marks_the_frame_invalid_while_the_base_is_moved() -> None:
    ref = Reference()
    core = _core("watch", ref)
    now = _home(core, WORLD)
    homing = core.homing.state.homing
    assert homing is not None and homing.reference is not None
    assert homing.reference.tracker == "ref1" and homing.reference.samples == N
    core.tick(now, 0.0)
    status = core.status(now)
    assert status.reference is not None and status.reference.state == "ok"
    assert status.reference.drift_mm == pytest.approx(0.0, abs=1e-6) and status.frame_valid
    # A base station was bumped: 20 mm and 2 deg.
    change = _change((0.9998477, 0.0, 0.0, 0.0174524), [0.02, 0.0, 0.0])
    ref.world = _moved(WORLD, change)
    effects = core.tick(now, 0.0)
    status = core.status(now)
    assert status.reference is not None and status.reference.state == "drifted"
    assert status.reference.drift_deg == pytest.approx(2.0, abs=1e-4)
    assert status.frame_valid is False and status.last_error is not None
    assert status.last_error.error == "frame_drift"
    assert effects is not None
    _p, valid = _pose_c(core, ref.world, now)
    assert valid is False
    # Lost: no evidence either way, the validity stays as it was.
    ref.lost = True
    core.tick(now, 0.0)
    assert core.status(now).reference.state == "lost" and core.status(now).frame_valid is False  # type: ignore[union-attr]
    ref.lost, ref.world = False, WORLD  # moved back
    core.tick(now, 0.0)
    assert core.status(now).frame_valid is True
    _p, valid = _pose_c(core, WORLD, now)
    assert valid


def test_compensate_mode_keeps_homed_poses_in_the_cell_frame() -> None:
    ref = Reference()
    core = _core("compensate", ref)
    now = _home(core, WORLD)
    core.tick(now, 0.0)
    truth, _ = _pose_c(core, WORLD, now)
    change = _change((0.9998477, 0.0, 0.0, 0.0174524), [0.02, 0.0, 0.0])
    moved = _moved(WORLD, change)
    ref.world = moved
    stale, _ = _pose_c(core, moved, now)  # before the next tick: the uncorrected frame
    assert np.linalg.norm(stale - truth) > 0.015
    core.tick(now, 0.0)
    corrected, valid = _pose_c(core, moved, now)
    np.testing.assert_allclose(corrected, truth, atol=1e-9)
    assert valid
    status = core.status(now)
    assert status.reference is not None and status.reference.state == "drifted"
    assert status.reference.correction is not None
    assert status.reference.correction.rotation_deg == pytest.approx(2.0, abs=1e-4)
    assert status.frame_valid and status.last_error is None  # compensated, not an error
    ref.lost = True
    core.tick(now, 0.0)
    _p, valid = _pose_c(core, moved, now)
    assert valid is False  # REF lost: no evidence that the correction still holds


def _teach(
    core: TrackerCore, world: World, point: tuple[Point, Rotation], now: float
) -> tuple[CommandResult, float]:
    """Teaches the next point from ``world``'s samples: the one reply, and the time after."""
    return _window(core, "teach", world, point, now)


POINTS = [(P1_C, R_P1), (P2_C, R_P2), (P3_C, R_P3)]
BUMP = _change((0.9998477, 0.0, 0.0, 0.0174524), [0.02, 0.0, 0.0])  # 20 mm and 2 deg


@pytest.mark.parametrize("bumped_before", [2, 3])
def test_a_base_bumped_between_points_refuses_the_next_point(bumped_before: int) -> None:
    """Issue 19 defect 1: REF's pose is recorded at every point; a bump after P1 (or P2)
    refuses the next point with ``reference_moved`` and discards the sequence."""
    ref = Reference()
    core = _core("watch", ref)
    now = 100.0
    for index in range(bumped_before - 1):
        result, now = _teach(core, WORLD, POINTS[index], now)
        assert result.ok, result
    moved = _moved(WORLD, BUMP)
    ref.world = moved  # the base stations moved: REF and the tracker are both seen moved
    result, now = _teach(core, moved, POINTS[bumped_before - 1], now)
    assert isinstance(result, CommandFailure) and result.error == "reference_moved", result
    before, after = (np.array(w.raw(REF_C, R_REF).position) for w in (WORLD, moved))
    expected_mm = float(np.linalg.norm(after - before)) * 1000.0
    assert f"moved {expected_mm:.1f} mm / 2.00 deg since P1" in result.message
    assert "teach again from P1" in result.message
    assert core.homing.teach_point_order == 0 and not core.homing.home_done
    for point in POINTS:  # the whole sequence again, in the moved base: a good homing
        result, now = _teach(core, moved, point, now)
        assert result.ok, result
    assert core.homing.home_done
    probe, valid = _pose_c(core, moved, now)
    np.testing.assert_allclose(probe, (0.3, 0.2, 0.1), atol=1e-9)
    assert valid


def test_a_reference_moved_less_than_the_limit_during_the_teach_is_accepted() -> None:
    ref = Reference()
    core = _core("watch", ref)
    result, now = _teach(core, WORLD, POINTS[0], 100.0)
    small = _change((1.0, 0.0, 0.0, 0.0), [0.0029, 0.0, 0.0])  # 2.9 mm < 3 mm
    ref.world = _moved(WORLD, small)
    for point in POINTS[1:]:
        result, now = _teach(core, WORLD, point, now)
        assert result.ok, result
    assert core.homing.home_done


@pytest.mark.parametrize("lost_at", [1, 2, 3])
def test_a_missing_reference_refuses_the_point(lost_at: int) -> None:
    """Issue 19 defect 2: with a reference configured, a point (P3 included) that completes
    while REF is not tracked is refused ``reference_lost``; the same point is taught again."""
    ref = Reference()
    core = _core("watch", ref)
    now = 100.0
    for index in range(lost_at - 1):
        result, now = _teach(core, WORLD, POINTS[index], now)
        assert result.ok, result
    ref.lost = True
    result, now = _teach(core, WORLD, POINTS[lost_at - 1], now)
    assert isinstance(result, CommandFailure) and result.error == "reference_lost", result
    assert "ref1 is not tracked" in result.message and f"teach P{lost_at} again" in result.message
    assert core.homing.teach_point_order == lost_at - 1 and not core.homing.home_done
    ref.lost = False
    for point in POINTS[lost_at - 1 :]:
        result, now = _teach(core, WORLD, point, now)
        assert result.ok, result
    homing = core.homing.state.homing
    assert homing is not None and homing.reference is not None
    core.tick(now, 0.0)
    status = core.status(now)
    assert status.reference is not None and status.reference.state == "ok"
    ref.world = _moved(WORLD, BUMP)  # a later bump is now seen
    core.tick(now, 0.0)
    assert core.status(now).frame_valid is False


def test_a_reference_without_a_full_window_refuses_the_point() -> None:
    def partial() -> ReferenceReading:
        return ReferenceReading(mean=None, samples=4, lost=False)

    core = TrackerCore(
        "tracker",
        "vive1",
        HomingParams(avg_samples=N),
        loss_timeout_s=1.0,
        calibration_path="x.json",
        service=SERVICE,
        version="test",
        reference=ReferenceConfig("ref1", "watch", partial),
    )
    result, _now = _teach(core, WORLD, POINTS[0], 100.0)
    assert isinstance(result, CommandFailure) and result.error == "reference_lost"
    assert "only 4 samples" in result.message


def test_a_loaded_homing_without_a_reference_pose_is_reported_unwatched() -> None:
    cell = Cell()
    cell.home()
    state = cell.th.state
    calibration = Calibration(
        prefix="tracker", tracker="vive1", saved_at=None, parameters=cell.th.params, **dict(state)
    )
    core = _core("watch", Reference())
    effects = core.load_at_start(calibration, 0.0)
    assert any(
        level == "warning" and "holds no pose of the reference tracker ref1" in text
        for level, text in effects.logs
    ), effects.logs
    status = core.status(0.0)
    assert status.reference is not None and status.reference.state == "not_recorded"


# --- hysteresis of the drift state ----------------------------------------------------------


def _pose_at(drift_mm: float, drift_deg: float = 0.0) -> ReferencePose:
    """REF's pose moved by ``drift_mm`` along x and turned ``drift_deg`` about z."""
    rotation = Rotation.from_euler("z", drift_deg, degrees=True).as_matrix()
    return ReferencePose(np.array([drift_mm / 1000.0, 0.0, 0.0]), rotation)


STORED = _pose_at(0.0)


def _reading(pose: ReferencePose) -> ReferenceReading:
    return ReferenceReading(mean=pose, samples=N, lost=False)


@pytest.mark.parametrize("mode", ["watch", "compensate"])
def test_the_drift_state_enters_at_the_limit_and_leaves_below_the_release_threshold(
    mode: str,
) -> None:
    watch = ReferenceWatch(mode, limit_mm=3.0, limit_deg=0.5)  # type: ignore[arg-type]
    release_mm, release_deg = 3.0 * RELEASE_FRACTION, 0.5 * RELEASE_FRACTION
    steps = [
        (2.99, 0.0, "ok"),
        (3.0, 0.0, "drifted"),  # at the limit
        (2.0, 0.0, "drifted"),  # below the limit, above the release threshold
        (release_mm, 0.0, "drifted"),  # at the release threshold: still drifted
        (release_mm - 0.01, 0.0, "ok"),
        (0.0, 0.5, "drifted"),
        (0.0, release_deg, "drifted"),
        (release_mm - 0.01, release_deg - 0.01, "ok"),
    ]
    for drift_mm, drift_deg, state in steps:
        verdict = watch.judge(STORED, _reading(_pose_at(drift_mm, drift_deg)))
        assert verdict.state == state, (drift_mm, drift_deg, verdict)
        assert verdict.frame_valid is (mode == "compensate" or state == "ok")
    watch.judge(STORED, _reading(_pose_at(5.0)))
    lost = watch.judge(STORED, ReferenceReading(mean=None, samples=0, lost=True))
    assert lost.state == "lost"
    back = watch.judge(STORED, _reading(_pose_at(2.0)))  # the hysteresis survives a loss
    assert back.state == "drifted"
    rehomed = watch.judge(_pose_at(1.9), _reading(_pose_at(2.0)))  # a new homing: afresh
    assert rehomed.state == "ok"


@settings(PROPERTY_SETTINGS, max_examples=50)
@given(
    st.lists(st.floats(-0.9, 0.9), min_size=1, max_size=400),
    st.sampled_from(["watch", "compensate"]),
)
def test_noise_about_the_limit_changes_the_status_at_most_once(
    noise_mm: list[float], mode: str
) -> None:
    """Issue 19 defect 3: REF at exactly the limit with noise well inside the hysteresis band
    enters ``drifted`` at most once; the status document changes with it at most once."""
    ref = _Fixed()
    core = TrackerCore(
        "tracker",
        "vive1",
        HomingParams(avg_samples=N),
        loss_timeout_s=1.0,
        calibration_path="x.json",
        service=SERVICE,
        version="test",
        reference=ReferenceConfig("ref1", mode, ref.read),  # type: ignore[arg-type]
    )
    now = _home(core, WORLD)
    core.tick(now, 0.0)
    core.status_changed()
    changes = 0
    for n in noise_mm:
        ref.offset_mm = 3.0 + n
        core.tick(now, 0.0)
        changes += core.status_changed()
    assert changes <= 1


class _Fixed(Reference):
    """REF in WORLD, moved along F_b's x by ``offset_mm``."""

    def __init__(self) -> None:
        super().__init__()
        self.offset_mm = 0.0

    def read(self) -> ReferenceReading:
        reading = super().read()
        assert reading.mean is not None
        shifted = reading.mean.position + np.array([self.offset_mm / 1000.0, 0.0, 0.0])
        return _reading(ReferencePose(shifted, reading.mean.rotation))


# --- a verify whose figures would overflow --------------------------------------------------


@pytest.mark.parametrize("x", [1e306, -1e308, 3.5e7, float("nan")])
def test_an_expected_point_no_homed_point_can_reach_is_refused(x: float) -> None:
    """Issue 19 defect 4: ``expected`` (1e306, 0, 0) m is finite but its deviation in mm
    overflows; it is refused ``bad_request`` with a sentence before any window is averaged."""
    cell = Cell()
    cell.home()
    refusal = cell.th.start_verify(cell.now, VerifyTarget(expected_c=(x, 0.0, 0.0)))
    assert refusal is not None and refusal.error == "bad_request"
    assert "no homed point is farther from P1" in refusal.message
    assert not cell.th.waiting_for_avg
    assert cell.th.start_verify(cell.now, VerifyTarget(expected_c=(3.4e7, 0.0, 0.0))) is None


def test_a_window_whose_figures_overflow_still_gets_a_reply() -> None:
    """Whatever a window's numbers do, the averaging ends with a result (here samples far
    beyond the input bounds, which the adapters refuse, fed to the core directly)."""
    cell = Cell()
    cell.home()
    assert cell.th.start_verify(cell.now, VerifyTarget(point=1)) is None
    far = [Sample((1e306, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)) for _ in range(N)]
    with pytest.warns(RuntimeWarning, match="overflow"):
        result = cell.window(far)
    assert isinstance(result, CommandFailure) and result.error == "internal", result
    assert "verify P1 failed" in result.message and "nothing changed" in result.message
    assert not cell.th.waiting_for_avg


def _zero(core: TrackerCore, world: World, now: float) -> tuple[CommandResult, float]:
    """Zeroes on ``world``'s samples at P1: the one reply, and the time after."""
    return _window(core, "zero", world, (P1_C, R_P1), now)


def _window(
    core: TrackerCore,
    name: Literal["teach", "zero"],
    world: World,
    point: tuple[Point, Rotation],
    now: float,
) -> tuple[CommandResult, float]:
    """Runs ``name`` on a still window of ``world``'s samples at ``point`` (saves succeed): the
    one reply, and the time after."""
    p, r = point
    effects = core.command(Request(name), HELD_QUERY, now, 0.0)
    results = [result for _holder, result in effects.replies]
    for s in still(world, p, r):
        now += 0.004
        _pose, sampled = core.sample(s, now, 0.0)
        if sampled is not None and sampled.save is not None:
            sampled = core.saved(None, 0.0)
        results += [] if sampled is None else [result for _holder, result in sampled.replies]
    assert len(results) == 1, results
    return results[0], now


def test_zero_is_refused_while_the_frame_is_not_valid() -> None:
    """A zero taken while the reference says the base moved would store an offset in a wrong
    frame that later passes for a good one: refused ``frame_drift``; zero works once it is back."""
    ref = Reference()
    core = _core("watch", ref)
    now = _home(core, WORLD)
    moved = _moved(WORLD, BUMP)
    ref.world = moved
    core.tick(now, 0.0)
    assert core.status(now).frame_valid is False
    result, now = _zero(core, moved, now)
    assert isinstance(result, CommandFailure) and result.error == "frame_drift", result
    assert not core.homing.zero_done
    ref.world = WORLD
    core.tick(now, 0.0)
    result, now = _zero(core, WORLD, now)
    assert result.ok and core.homing.zero_done, result
