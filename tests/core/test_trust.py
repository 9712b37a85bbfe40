"""Keeping the frame true, in the core (contract §9): uncertainty of a homing, a reference
tracker in watch and compensate mode. No network: the reference's readings are given by a
plain function, as the adapter's rolling mean gives them.

Expected values come from scipy and the known hidden frames of :mod:`support.cells`.
"""

from __future__ import annotations

from datetime import datetime, timezone

import numpy as np
import pytest
from hypothesis import given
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
    World,
    still,
)
from support.strategies import PROPERTY_SETTINGS, unit_quaternions
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import ServiceInfo, TeachHomedResult
from tracker_homing.core.homing import Proposal, VerifyTarget
from tracker_homing.core.reference import BaseChange, ReferencePose, ReferenceReading
from tracker_homing.core.requests import Request
from tracker_homing.core.tracker import ReferenceConfig, TrackerCore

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
            _pose, _payload, effects = core.sample(s, now, 0.0)
            if effects is not None and effects.save is not None:
                core.saved(None, 0.0)
    assert core.homing.home_done
    return now


def _pose_c(core: TrackerCore, world: World, now: float) -> tuple[np.ndarray, bool]:
    pose, _payload, _effects = core.sample(world.raw((0.3, 0.2, 0.1), R_P1), now, 0.0)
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


def test_a_homing_without_a_usable_reference_records_none() -> None:
    ref = Reference()
    ref.lost = True
    core = _core("watch", ref)
    now = _home(core, WORLD)
    assert core.homing.state.homing is not None and core.homing.state.homing.reference is None
    core.tick(now, 0.0)
    status = core.status(now)
    assert status.reference is not None and status.reference.state == "not_recorded"
    assert status.frame_valid
