"""TrackerHoming's fitted frame (contract §10): teach?at records points, fit proposes the
frame through the same save path as P3, fit?drop leaves one out, and restore puts a saved
state back. The hidden frame is WORLD (support/cells.py); the homed outputs must give back
the known F_c poses, derived from WORLD, not from the code."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from support.cells import (
    EXACT,
    PROBES,
    R_P1,
    WORLD,
    Cell,
    assert_output_pose,
    error_of,
    still,
)
from tracker_homing.contract.calibration import CalibrationState, FittedHoming
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import FitResult, LoadRevisionResult, TeachAtResult
from tracker_homing.core.geometry import frame_from_points
from tracker_homing.core.homing import Proposal
from tracker_homing.core.validation import check_state

KNOWN_C = [(0.0, 0.0, 0.0), (0.8, 0.0, 0.0), (0.3, 0.5, 0.0), (0.8, 0.5, 0.2), (0.0, 0.5, 0.3)]


def teach_at(
    cell: Cell, at_c: tuple[float, float, float], where_c: tuple[float, ...] | None = None
) -> TeachAtResult:
    """Holds the tracker at ``where_c`` (default ``at_c``) and records it as ``at_c``."""
    assert cell.th.start_teach_at(cell.now, at_c) is None
    result = cell.window(still(WORLD, where_c or at_c, R_P1, n=cell.th.params.avg_samples))
    assert isinstance(result, TeachAtResult), result
    return result


def fitted(cell: Cell, drop: int | None = None) -> FitResult:
    proposal = cell.th.fit(drop)
    assert isinstance(proposal, Proposal), proposal
    result = cell.th.accept(proposal)
    assert isinstance(result, FitResult)
    return result


def test_points_on_the_axes_give_the_three_point_frame_and_outputs() -> None:
    cell = Cell()
    for k, at in enumerate(KNOWN_C[:3], start=1):
        recorded = teach_at(cell, at)
        assert (recorded.fit_point, recorded.fit_points) == (k, k)
        assert cell.th.home_done is False  # recording changes no frame
    result = fitted(cell)
    assert result.points == 3 and result.outliers == [] and result.home_done
    homing = cell.th.state.homing
    assert isinstance(homing, FittedHoming)
    p1, p2, p3 = (WORLD.origin + WORLD.r_bc.apply(np.array(p)) for p in KNOWN_C[:3])
    np.testing.assert_allclose(np.array(homing.r_bc), frame_from_points(p1, p2, p3), atol=EXACT)
    np.testing.assert_allclose(homing.origin.as_tuple(), p1, atol=EXACT)
    for p_c, r_c in PROBES:
        assert_output_pose(cell.out(WORLD.raw(p_c, r_c)), p_c, r_c)
    assert check_state(cell.th.state, cell.th.params) is None


def test_fit_needs_three_points_and_a_free_window() -> None:
    cell = Cell()
    teach_at(cell, KNOWN_C[0])
    error_of(cell.th.fit(), "too_few_points")
    assert cell.th.start_teach_at(cell.now, KNOWN_C[1]) is None
    error_of(cell.th.fit(), "busy")


def test_at_most_32_points_are_recorded() -> None:
    cell = Cell(HomingParams(avg_samples=2))
    for k in range(32):
        teach_at(cell, (0.01 * k, 0.02 * (k % 5), 0.0))
    error_of(cell.th.start_teach_at(cell.now, (1.0, 1.0, 1.0)), "too_many_points")


def test_drop_is_kept_once_saved_and_a_refused_save_keeps_the_points() -> None:
    cell = Cell()
    for at in KNOWN_C:
        where = at
        if at == KNOWN_C[3]:
            where = (at[0], at[1] + 0.010, at[2])  # held 10 mm off its known position
        teach_at(cell, at, where)
    first = fitted(cell)
    assert first.outliers == [4] and first.worst_point == 4
    proposal = cell.th.fit(drop=4)
    assert isinstance(proposal, Proposal)
    cell.th.refuse(proposal, "save_failed", "disk full")
    assert fitted(cell).points == 5  # the refused drop changed nothing
    dropped = fitted(cell, drop=4)
    assert dropped.points == 4 and dropped.dropped == 4 and dropped.outliers == []
    assert dropped.rms_mm == pytest.approx(0.0, abs=1e-9)
    assert fitted(cell).points == 4
    error_of(cell.th.fit(drop=5), "bad_request")


def test_a_three_point_homing_or_reset_forgets_the_recorded_points() -> None:
    cell = Cell()
    for at in KNOWN_C[:3]:
        teach_at(cell, at)
    cell.home()
    error_of(cell.th.fit(), "too_few_points")
    for at in KNOWN_C[:3]:
        teach_at(cell, at)
    cell.th.reset()
    error_of(cell.th.fit(), "too_few_points")


def test_a_loaded_fitted_frame_brings_its_points() -> None:
    cell = Cell()
    for at in KNOWN_C:
        teach_at(cell, at)
    fitted(cell)
    state = cell.th.state
    other = Cell()
    assert other.th.load(state).ok
    assert fitted(other, drop=5).points == 4


def test_restore_proposes_the_saved_state_exactly() -> None:
    cell = Cell()
    cell.home()
    older = cell.th.state
    for at in KNOWN_C:
        teach_at(cell, at)
    fitted(cell)
    proposal = cell.th.restore(older, 1)
    assert isinstance(proposal, Proposal) and proposal.state == older
    result = cell.th.accept(proposal)
    assert isinstance(result, LoadRevisionResult) and result.revision == 1
    assert cell.th.state == older
    broken = CalibrationState(homing=older.homing.model_copy(update={"r_bc": np.eye(3).tolist()}))  # type: ignore[union-attr]
    error_of(cell.th.restore(broken, 2), "invalid_file")


def test_a_fitted_state_that_its_points_do_not_give_is_invalid() -> None:
    cell = Cell()
    for at in KNOWN_C:
        teach_at(cell, at)
    fitted(cell)
    homing = cell.th.state.homing
    assert isinstance(homing, FittedHoming)
    turned = Rotation.from_rotvec([0.0, 0.0, 1e-3]).as_matrix() @ np.array(homing.r_bc)
    for change, words in (
        ({"r_bc": turned.tolist()}, "r_bc does not match"),
        ({"origin": homing.origin.model_copy(update={"x": homing.origin.x + 1e-3})}, "origin"),
        ({"quality": homing.quality.model_copy(update={"outliers": [1]})}, "outliers"),
        ({"points": homing.points[:2]}, "too_few_points"),
    ):
        state = CalibrationState(homing=homing.model_copy(update=change))
        problem = check_state(state, cell.th.params)
        assert problem is not None and words in problem, (change.keys(), problem)
