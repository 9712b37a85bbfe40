"""The state machine's phases, ``cancel`` and ``verify`` (contract §4): no network, no files.

Expected deviations come from the known hidden frame of :mod:`support.cells` (scipy), not
from the code under test.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from support.cells import (
    P1_C,
    P2_C,
    P3_C,
    R_P1,
    R_P2,
    R_P3,
    WORLD,
    Cell,
    N,
    assert_flags,
    error_of,
    snapshot,
    still,
)
from tracker_homing.contract.calibration import CalibrationState
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import CancelResult, VerifyResult
from tracker_homing.core.homing import Phase, Proposal, ProposalPending, VerifyTarget
from tracker_homing.core.samples import Sample
from tracker_homing.core.validation import check_state

TOL_MM = 1e-6


def _p3_proposal() -> tuple[Cell, Proposal]:
    cell = Cell()
    cell.ok(cell.teach(still(WORLD, P1_C, R_P1)))
    cell.ok(cell.teach(still(WORLD, P2_C, R_P2)))
    proposal = cell.teach(still(WORLD, P3_C, R_P3))
    assert isinstance(proposal, Proposal)
    return cell, proposal


# --- phases ----------------------------------------------------------------------------------


def test_the_phase_follows_the_commands() -> None:
    cell = Cell()
    seen = [cell.th.phase]
    assert cell.th.start_teach(cell.now) is None
    seen.append(cell.th.phase)
    cell.ok(cell.window(still(WORLD, P1_C, R_P1)))
    seen.append(cell.th.phase)
    cell, proposal = _p3_proposal()
    seen.append(cell.th.phase)
    cell.th.accept(proposal)
    seen.append(cell.th.phase)
    assert seen == [Phase.IDLE, Phase.AVERAGING, Phase.IDLE, Phase.PROPOSAL, Phase.IDLE]


ENTRY_POINTS: dict[str, Callable[[Cell], object]] = {
    "feed": lambda c: c.th.feed(WORLD.raw(P1_C, R_P1), c.now),
    "tick": lambda c: c.th.tick(c.now),
    "teach": lambda c: c.th.start_teach(c.now),
    "zero": lambda c: c.th.start_zero(c.now),
    "verify": lambda c: c.th.start_verify(c.now, VerifyTarget(point=1)),
    "reset": lambda c: c.th.reset(),
    "cancel": lambda c: c.th.cancel(),
    "load": lambda c: c.th.load(CalibrationState()),
    "busy": lambda c: c.th.busy("load"),
    "abort": lambda c: c.th.abort("shutting_down", "stopping"),
}


@pytest.mark.parametrize("entry", list(ENTRY_POINTS))
def test_every_entry_point_refuses_to_run_past_a_pending_proposal(entry: str) -> None:
    """Teach P3, then reset/load/... before accept(): the old holes brought a homing back."""
    cell, proposal = _p3_proposal()
    with pytest.raises(ProposalPending):
        ENTRY_POINTS[entry](cell)
    assert cell.th.phase is Phase.PROPOSAL
    # The proposal is still the one to resolve, and refusing it leaves the old state.
    cell.th.refuse(proposal, "save_failed", "disk full")
    assert_flags(cell.th, 2, False, False, False)
    assert cell.th.state == CalibrationState()


# --- cancel ----------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["teach", "zero", "verify"])
def test_cancel_ends_the_averaging_and_changes_nothing_else(command: str) -> None:
    cell = Cell()
    cell.home()
    before, outputs = cell.th.state, snapshot(cell)
    started = {
        "teach": lambda: cell.th.start_teach(cell.now),
        "zero": lambda: cell.th.start_zero(cell.now),
        "verify": lambda: cell.th.start_verify(cell.now, VerifyTarget(point=2)),
    }[command]()
    assert started is None
    for s in still(WORLD, P2_C, R_P2)[: N - 1]:
        cell.feed(s)
    ended, result = cell.th.cancel()
    assert ended is not None
    error_of(ended, "cancelled")
    what = {"teach": "teach P1", "zero": "zero", "verify": "verify P2"}[command]
    assert ended.command == command and ended.message.startswith(what)
    assert isinstance(result, CancelResult) and result.ok and result.cancelled == what
    assert cell.th.phase is Phase.IDLE and cell.th.pending is None
    assert cell.th.state is before and snapshot(cell) == outputs
    assert_flags(cell.th, 3, True, False, False)
    # The sample that would have completed the window is a plain sample now.
    _pose, finished = cell.feed(still(WORLD, P2_C, R_P2)[-1])
    assert finished is None


def test_cancel_with_nothing_pending_is_an_ok_no_op() -> None:
    cell = Cell()
    cell.ok(cell.teach(still(WORLD, P1_C, R_P1)))
    ended, result = cell.th.cancel()
    assert ended is None
    assert result.ok and result.cancelled is None and result.message == "nothing to cancel"
    assert_flags(cell.th, 1, False, False, False)
    # The teach order is kept: the next teach is P2.
    assert cell.ok(cell.teach(still(WORLD, P2_C, R_P2))).model_dump()["point"] == 2


def test_a_cancelled_teach_is_taught_again_as_the_same_point() -> None:
    cell = Cell()
    cell.ok(cell.teach(still(WORLD, P1_C, R_P1)))
    assert cell.th.start_teach(cell.now) is None
    cell.th.cancel()
    assert cell.ok(cell.teach(still(WORLD, P2_C, R_P2))).model_dump()["point"] == 2


# --- verify ----------------------------------------------------------------------------------


def _verify(cell: Cell, target: VerifyTarget, window: list[Sample]) -> VerifyResult:
    assert cell.th.start_verify(cell.now, target) is None
    assert cell.th.pending is not None and cell.th.pending.command == "verify"
    result = cell.window(window)
    assert isinstance(result, VerifyResult), result
    return result


@pytest.mark.parametrize(
    ("point", "p_c", "r_c"), [(1, P1_C, R_P1), (2, P2_C, R_P2), (3, P3_C, R_P3)]
)
def test_verify_at_the_taught_points_deviates_by_nothing(
    point: int, p_c: tuple[float, float, float], r_c: Rotation
) -> None:
    cell = Cell()
    cell.home()
    before = cell.th.state
    target = VerifyTarget(point=point)  # type: ignore[arg-type]
    result = _verify(cell, target, still(WORLD, p_c, r_c, noise_m=1e-4))
    assert result.point == point and result.within_tolerance
    assert result.deviation_mm < TOL_MM
    np.testing.assert_allclose(result.expected_c.as_tuple(), p_c, atol=1e-9)
    np.testing.assert_allclose(result.measured_c.as_tuple(), p_c, atol=1e-9)
    assert result.tolerance_mm == HomingParams().verify_tolerance_mm
    assert result.samples == N and result.rms_mm > 0.0
    assert cell.th.state is before
    assert_flags(cell.th, 3, True, False, False)


def test_verify_reports_a_known_offset_along_the_cell_axes() -> None:
    cell = Cell()
    cell.home()
    offset_c = np.array([0.003, -0.001, 0.0025])  # [m], in F_c
    moved = tuple(np.add(P2_C, offset_c))
    result = _verify(cell, VerifyTarget(point=2), still(WORLD, moved, R_P2))
    np.testing.assert_allclose(result.deviation_c_mm.as_tuple(), offset_c * 1000.0, atol=1e-6)
    assert result.deviation_mm == pytest.approx(float(np.linalg.norm(offset_c)) * 1000.0)
    assert result.within_tolerance is False  # 4.0 mm against the 2 mm default
    assert "outside" in result.message


def test_verify_of_an_expected_point_in_the_cell_frame() -> None:
    cell = Cell()
    cell.home()
    cell.ok(cell.zero(still(WORLD, P3_C, R_P3)))  # the zero must not matter: F_c, not output
    expected = (0.25, 0.15, -0.05)
    measured = (0.2515, 0.15, -0.05)
    result = _verify(cell, VerifyTarget(expected_c=expected), still(WORLD, measured, R_P1))
    assert result.point is None
    np.testing.assert_allclose(result.expected_c.as_tuple(), expected, atol=1e-12)
    np.testing.assert_allclose(result.deviation_c_mm.as_tuple(), (1.5, 0.0, 0.0), atol=1e-6)
    assert result.within_tolerance is True


def test_verify_refuses_before_homing_and_when_busy() -> None:
    cell = Cell()
    error_of(cell.th.start_verify(cell.now, VerifyTarget(point=1)), "not_homed")
    cell.home()
    assert cell.th.start_teach(cell.now) is None
    error_of(cell.th.start_verify(cell.now, VerifyTarget(point=1)), "busy")


@pytest.mark.parametrize(
    "target",
    [VerifyTarget(), VerifyTarget(point=1, expected_c=(0.0, 0.0, 0.0))],
    ids=["neither", "both"],
)
def test_verify_needs_exactly_one_target(target: VerifyTarget) -> None:
    cell = Cell()
    cell.home()
    error_of(cell.th.start_verify(cell.now, target), "bad_request")


def test_verify_of_a_moving_tracker_is_moved_and_changes_nothing() -> None:
    cell = Cell()
    cell.home()
    before = cell.th.state
    window = still(WORLD, P1_C, R_P1)
    window[-1] = WORLD.raw((0.0, 0.0, 0.010), R_P1)
    assert cell.th.start_verify(cell.now, VerifyTarget(point=1)) is None
    error_of(cell.window(window), "moved")
    assert cell.th.state is before


def test_a_reset_or_load_during_verify_ends_it() -> None:
    cell = Cell()
    cell.home()
    assert cell.th.start_verify(cell.now, VerifyTarget(point=1)) is None
    ended, _ = cell.th.reset()
    assert ended is not None and error_of(ended, "cancelled").command == "verify"
    error_of(cell.th.start_verify(cell.now, VerifyTarget(point=1)), "not_homed")


# --- a homing under other parameters ----------------------------------------------------------


def test_a_homing_loaded_under_stricter_parameters_zeroes_and_saves_with_its_own() -> None:
    """Taught with |P1P2| = 0.8 m under the default minimum, loaded where P2 must be 1 m
    away: it loads, and the zero's proposal is a state the validator accepts (the points
    against the parameters they were taught under, the zero against the current ones)."""
    taught = Cell()
    taught.home()
    homing = taught.th.state.homing
    assert homing is not None and homing.parameters == taught.th.params
    stricter = HomingParams(avg_samples=N, min_point_distance_m=1.0)
    assert check_state(CalibrationState(homing=homing), stricter) is None  # its own parameters
    cell = Cell(stricter)
    assert cell.th.load(CalibrationState(homing=homing), taught.th.params).ok
    proposal = cell.zero(still(WORLD, (0.1, 0.2, 0.0), R_P2))
    assert isinstance(proposal, Proposal)
    assert proposal.state.homing == homing and proposal.state.zero is not None
    assert check_state(proposal.state, stricter) is None
    cell.ok(proposal)
    # the next homing is taught under the parameters in force: P2 0.8 m from P1 is too close
    cell.ok(cell.teach(still(WORLD, P1_C, R_P1)))
    error_of(cell.teach(still(WORLD, P2_C, R_P2)), "too_close")
