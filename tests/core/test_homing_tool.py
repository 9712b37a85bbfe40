"""The tool tip in the state machine (contract §10): pivot, then every position is the tip's.

The hidden frame is :data:`support.cells.WORLD`; the tool's tip is TIP_TR in the tracker frame.
Expected positions are built with scipy from that truth (a tip at a known F_c point means the
tracker origin is there minus the rotated tip), never from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from support.cells import P1_C, P2_C, P3_C, R_P1, R_P2, R_P3, WORLD, Cell, N, error_of, vec, wxyz
from tracker_homing.contract.calibration import CalibrationState, Homing
from tracker_homing.contract.params import HomingParams
from tracker_homing.contract.payloads import PivotResult, ToolOffset, ToolResult, Vector3
from tracker_homing.core.homing import Proposal
from tracker_homing.core.samples import Sample
from tracker_homing.core.validation import check_state

TIP_TR = np.array([0.01, 0.02, 0.18])  # [m]
DIVOT_C = np.array([0.25, 0.1, 0.0])  # where the divot is, in F_c [m]
PIVOT_N = 240


def tip_sample(p_c: object, r_c: Rotation, tip: np.ndarray = TIP_TR) -> Sample:
    """The raw sample of a tracker whose TIP is at ``p_c`` (F_c) with orientation ``r_c``."""
    r_b = WORLD.r_bc * r_c
    tip_b = WORLD.origin + WORLD.r_bc.apply(np.asarray(p_c, dtype=np.float64))
    return Sample(vec(tip_b - r_b.apply(tip)), wxyz(r_b))


def wobble(tilt_deg: float, n: int = PIVOT_N, slide_mm: float = 0.0) -> list[Sample]:
    """The tip in the divot while the tracker tilts by ``tilt_deg`` in every direction
    (``slide_mm``: the tip slides that far back and forth instead of staying put)."""
    out = []
    for k in range(n):
        phase = 2.0 * math.pi * 3.0 * k / n
        tilt = Rotation.from_rotvec(
            [math.radians(tilt_deg) * math.cos(phase), math.radians(tilt_deg) * math.sin(phase), 0]
        )
        slide = np.array([slide_mm * 1e-3 * math.sin(7.0 * phase), 0.0, 0.0])
        out.append(tip_sample(DIVOT_C + slide, R_P1 * tilt))
    return out


def params(**changes: object) -> HomingParams:
    return HomingParams(avg_samples=N, pivot_samples=PIVOT_N).model_copy(update=changes)


def pivoted(cell: Cell, samples: list[Sample] | None = None) -> PivotResult:
    assert cell.th.start_pivot(cell.now) is None
    finished = cell.window(wobble(25.0) if samples is None else samples)
    assert isinstance(finished, Proposal), finished
    result = cell.th.accept(finished)
    assert isinstance(result, PivotResult)
    return result


def test_a_pivot_finds_the_tip_and_the_divot() -> None:
    cell = Cell(params())
    result = pivoted(cell)
    np.testing.assert_allclose(result.tip_offset_m.as_tuple(), TIP_TR, atol=1e-9, rtol=0)
    divot_b = WORLD.origin + WORLD.r_bc.apply(DIVOT_C)
    np.testing.assert_allclose(result.pivot_b.as_tuple(), divot_b, atol=1e-9, rtol=0)
    assert result.rotation_range_deg == pytest.approx(50.0, abs=1e-6)
    assert result.samples == PIVOT_N
    assert cell.th.tool is not None and cell.th.state.tool == cell.th.tool


def test_after_a_pivot_the_raw_output_is_the_tip() -> None:
    cell = Cell(params())
    pivoted(cell)
    r_c = Rotation.from_euler("ZYX", [12.0, 34.0, -56.0], degrees=True)
    pose = cell.out(tip_sample((0.4, -0.2, 0.3), r_c))
    assert pose.frame == "raw"
    expected_b = WORLD.origin + WORLD.r_bc.apply([0.4, -0.2, 0.3])
    np.testing.assert_allclose(pose.position, expected_b, atol=1e-9, rtol=0)


def test_a_tool_keeps_every_sample_on_the_python_path() -> None:
    """The native kernel applies no tool: with one in force output_state() hands it nothing,
    so every sample goes through feed(), which does (None before the pivot, as a control)."""
    cell = Cell(params())
    assert cell.th.output_state() is not None
    pivoted(cell)
    assert cell.th.output_state() is None


def test_homing_with_the_tip_teaches_the_tip_s_points() -> None:
    cell = Cell(params())
    pivoted(cell)
    for p_c, r_c in ((P1_C, R_P1), (P2_C, R_P2)):
        cell.ok(cell.teach([tip_sample(p_c, r_c)] * N))
    proposal = cell.teach([tip_sample(P3_C, R_P3)] * N)
    assert isinstance(proposal, Proposal)
    homing = proposal.state.homing
    assert isinstance(homing, Homing)
    for window, p_c in ((homing.p1, P1_C), (homing.p2, P2_C), (homing.p3, P3_C)):
        expected_b = WORLD.origin + WORLD.r_bc.apply(p_c)
        np.testing.assert_allclose(window.position.as_tuple(), expected_b, atol=1e-9, rtol=0)
    np.testing.assert_allclose(homing.r_bc, WORLD.r_bc.as_matrix(), atol=1e-9, rtol=0)
    assert proposal.state.tool == cell.th.tool
    cell.ok(proposal)
    probe_c, probe_r = (
        (0.31, -0.27, 0.42),
        Rotation.from_euler("ZYX", [5.0, 6.0, 7.0], degrees=True),
    )
    pose = cell.out(tip_sample(probe_c, probe_r))
    np.testing.assert_allclose(pose.position, probe_c, atol=1e-9, rtol=0)
    np.testing.assert_allclose(np.array(pose.rotmat), probe_r.as_matrix(), atol=1e-9, rtol=0)


def test_a_window_with_five_degrees_of_rotation_is_refused() -> None:
    cell = Cell(params())
    assert cell.th.start_pivot(cell.now) is None
    failure = error_of(cell.window(wobble(2.5)), "too_little_rotation")  # ±2.5°: 5° in all
    assert "5.0 deg" in failure.message and "at least 20 deg" in failure.message
    assert cell.th.tool is None


def test_a_sliding_tip_is_refused_by_the_residual() -> None:
    cell = Cell(params(pivot_max_rms_mm=1.0))
    assert cell.th.start_pivot(cell.now) is None
    failure = error_of(cell.window(wobble(25.0, slide_mm=4.0)), "pivot_residual")
    assert "limit 1 mm" in failure.message
    assert cell.th.tool is None


def test_a_pivot_collects_pivot_samples_and_its_own_override() -> None:
    cell = Cell(params())
    assert cell.th.start_pivot(cell.now, samples=40) is None
    pending = cell.th.pending
    assert pending is not None and (pending.command, pending.target) == ("pivot", 40)
    error_of(Cell(params()).th.start_pivot(0.0, samples=5), "bad_request")


def test_reset_keeps_the_tool_and_load_takes_the_file_s() -> None:
    cell = Cell(params())
    pivoted(cell)
    tool = cell.th.tool
    cell.th.reset()
    assert cell.th.tool == tool
    result = cell.th.load(CalibrationState())
    assert result.ok and cell.th.tool is None
    sample = tip_sample((0.1, 0.2, 0.3), R_P2)
    np.testing.assert_allclose(cell.out(sample).position, sample.position, atol=1e-12, rtol=0)
    assert cell.th.load(CalibrationState(tool=tool)).ok
    assert cell.th.tool == tool


def test_clearing_the_tool_is_a_proposal_and_then_positions_are_the_origin_s() -> None:
    cell = Cell(params())
    pivoted(cell)
    proposal = cell.th.clear_tool()
    assert isinstance(proposal, Proposal) and proposal.state.tool is None
    assert cell.th.tool is not None  # not before it is saved
    result = cell.th.accept(proposal)
    assert isinstance(result, ToolResult) and result.cleared and result.tool is None
    sample = tip_sample((0.1, 0.2, 0.3), R_P2)
    np.testing.assert_allclose(cell.out(sample).position, sample.position, atol=1e-12, rtol=0)
    again = cell.th.clear_tool()
    assert isinstance(again, ToolResult) and not again.cleared


def test_a_stored_tool_farther_than_two_metres_is_invalid() -> None:
    far = ToolOffset(
        tip_offset_m=Vector3(x=0.0, y=0.0, z=2.5),
        pivot_b=Vector3(x=0.0, y=0.0, z=0.0),
        rms_mm=0.1,
        rotation_range_deg=40.0,
        samples=100,
    )
    problem = check_state(CalibrationState(tool=far), params())
    assert problem is not None and "tool.tip_offset_m" in problem
    near = far.model_copy(update={"tip_offset_m": Vector3(x=0.0, y=0.0, z=0.2)})
    assert check_state(CalibrationState(tool=near), params()) is None
