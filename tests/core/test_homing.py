"""State-machine tests of :class:`TrackerHoming` (contract §3 and 4): no network, no files.

The expected values come from a known hidden base frame built with scipy: a
``World`` holds R_bc and P1, turns known F_c poses into raw F_b samples, and the
homed outputs must give back those F_c poses. Noise is antithetic (every
perturbation is followed by its opposite), so a window's mean is exactly the
noiseless pose and its spread figures are known in closed form.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from support.cells import (
    EXACT,
    MOVED,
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
    assert_flags,
    assert_output_pose,
    assert_quat,
    assert_raw,
    assert_spread,
    error_of,
    expected_spread,
    rotation_of,
    snapshot,
    still,
)
from support.strategies import PROPERTY_SETTINGS, BaseFrame, base_frames, unit_quaternions
from tracker_homing.contract.calibration import CalibrationState, Homing, ZeroOffset
from tracker_homing.contract.params import MAX_WINDOW, HomingParams
from tracker_homing.contract.payloads import Quaternion, Vector3
from tracker_homing.core.homing import (
    Pending,
    Proposal,
)
from tracker_homing.core.samples import Sample

# --- homing ----------------------------------------------------------------------------------


def test_outputs_are_raw_before_any_command() -> None:
    cell = Cell()
    assert_flags(cell.th, 0, False, False, False)
    for p, r in PROBES:
        s = WORLD.raw(p, r)
        pose = cell.out(s)
        assert_raw(pose, s)
        assert (pose.home_done, pose.zero_done, pose.teach_point_order) == (False, False, 0)
        assert pose.waiting_for_avg is False


@pytest.mark.parametrize(("noise_m", "noise_rad"), [(0.0, 0.0), (0.0004, 0.001)])
def test_three_point_teach_gives_the_known_poses(noise_m: float, noise_rad: float) -> None:
    cell = Cell()
    cell.home(noise_m=noise_m, noise_rad=noise_rad)
    assert_flags(cell.th, 3, True, False, False)
    for p, r in PROBES:
        pose = cell.out(WORLD.raw(p, r))
        assert pose.frame == "homed"
        assert (pose.home_done, pose.zero_done, pose.teach_point_order) == (True, False, 3)
        assert_output_pose(pose, p, r)
    # R_bc in force is the hidden one.
    assert cell.th.state.homing is not None
    np.testing.assert_allclose(cell.th.state.homing.r_bc, WORLD.r_bc.as_matrix(), atol=EXACT)


def test_random_noise_gives_poses_close_to_the_known_ones() -> None:
    """Gaussian (not antithetic) noise of 0.3 mm / 0.05 deg: the error is of that order."""
    rng = np.random.default_rng(7)
    cell = Cell(HomingParams(avg_samples=200))

    def noisy(p_c: Point, r_c: Rotation) -> list[Sample]:
        out = []
        for _ in range(200):
            p = np.asarray(p_c) + rng.normal(size=3) * 0.0003
            r = r_c * Rotation.from_rotvec(rng.normal(size=3) * math.radians(0.05))
            out.append(WORLD.raw(p, r))
        return out

    cell.ok(cell.teach(noisy(P1_C, R_P1)))
    cell.ok(cell.teach(noisy(P2_C, R_P2)))
    cell.ok(cell.teach(noisy(P3_C, R_P3)))
    for p, r in PROBES:
        pose = cell.out(WORLD.raw(p, r))
        # 0.3 mm / sqrt(200) per point, levered by |p| / |P1P2| ≈ 4 at most.
        np.testing.assert_allclose(pose.position, p, atol=2e-4)
        rel = Rotation.from_matrix(np.array(pose.rotmat)) * r.inv()
        assert rel.magnitude() < math.radians(0.05)


@PROPERTY_SETTINGS
@given(
    frame=base_frames(),
    q1=unit_quaternions(),
    q2=unit_quaternions(),
    q3=unit_quaternions(),
    probe_q=unit_quaternions(),
    probe_p=st.tuples(*[st.floats(-5.0, 5.0)] * 3),
    a=st.floats(0.05, 3.0),
    b=st.floats(-2.0, 2.0),
    c=st.floats(0.05, 2.0),
)
def test_random_base_frames_give_the_known_poses(
    frame: BaseFrame,
    q1: tuple[float, float, float, float],
    q2: tuple[float, float, float, float],
    q3: tuple[float, float, float, float],
    probe_q: tuple[float, float, float, float],
    probe_p: tuple[float, float, float],
    a: float,
    b: float,
    c: float,
) -> None:
    """P2 = (a, 0, 0), P3 = (b, c, 0) in F_c with c > 0 and P3 well off the X axis."""
    angle = math.degrees(math.atan2(c, b))
    if min(angle, 180.0 - angle) < 6.0:
        b = 0.0  # keep the point well off the X axis (the check itself is tested elsewhere)
    world = World.of(frame)
    cell = Cell(HomingParams(avg_samples=2))
    points = [((0.0, 0.0, 0.0), q1), ((a, 0.0, 0.0), q2), ((b, c, 0.0), q3)]
    for i, (p, q) in enumerate(points):
        finished = cell.teach(still(world, p, rotation_of(q), n=2))
        result = cell.ok(finished)
        assert result.model_dump(mode="json")["point"] == i + 1
    r = rotation_of(probe_q)
    pose = cell.out(world.raw(probe_p, r))
    np.testing.assert_allclose(pose.position, probe_p, atol=EXACT, rtol=0)
    np.testing.assert_allclose(np.array(pose.rotmat), r.as_matrix(), atol=EXACT, rtol=0)
    assert_quat(pose.orientation, r)
    # Zero at the probe: the same pose then reads zero and identity, another pose p, R reads
    # p − p0 and R R0ᵀ.
    cell.ok(cell.zero(still(world, probe_p, r, n=2), n=2))
    pose = cell.out(world.raw(probe_p, r))
    np.testing.assert_allclose(pose.position, (0.0, 0.0, 0.0), atol=EXACT)
    np.testing.assert_allclose(np.array(pose.rotmat), np.eye(3), atol=EXACT)
    other_r = rotation_of(q1)
    pose = cell.out(world.raw((0.5, -0.25, 1.0), other_r))
    np.testing.assert_allclose(
        pose.position, np.array([0.5, -0.25, 1.0]) - np.array(probe_p), atol=EXACT
    )
    np.testing.assert_allclose(
        np.array(pose.rotmat), (other_r * r.inv()).as_matrix(), atol=EXACT, rtol=0
    )


def test_flags_and_results_at_each_step() -> None:
    cell = Cell()
    th = cell.th
    assert th.pending is None
    assert th.start_teach(cell.now) is None
    assert_flags(th, 0, False, False, True)
    assert th.pending == Pending("teach", 1, 0, N)
    window = still(WORLD, P1_C, R_P1, noise_m=0.001, noise_rad=0.002, seed=3)
    for k, s in enumerate(window[:-1]):
        pose, finished = cell.feed(s)
        assert finished is None
        assert pose.waiting_for_avg and pose.teach_point_order == 0
        assert th.pending == Pending("teach", 1, k + 1, N)
    pose, finished = cell.feed(window[-1])
    # The sample that completes the window already reports the new flags.
    assert not pose.waiting_for_avg and pose.teach_point_order == 1 and pose.frame == "raw"
    assert finished is not None
    result = cell.ok(finished)
    assert_flags(th, 1, False, False, False)
    d = result.model_dump(mode="json")
    assert d["point"] == 1 and d["samples"] == N
    assert_spread(d, expected_spread(N, 0.001, 0.002, 3))
    p1_b = WORLD.raw(P1_C, R_P1)
    np.testing.assert_allclose(
        [d["position_b"][k] for k in "xyz"], p1_b.position, atol=EXACT, rtol=0
    )
    assert (d["home_done"], d["zero_done"], d["teach_point_order"]) == (False, False, 1)

    result = cell.ok(cell.teach(still(WORLD, P2_C, R_P2)))
    assert result.model_dump(mode="json")["point"] == 2
    assert_flags(th, 2, False, False, False)

    assert th.start_teach(cell.now) is None
    assert th.pending == Pending("teach", 3, 0, N)
    proposal = cell.window(still(WORLD, P3_C, R_P3))
    assert isinstance(proposal, Proposal)
    # Not in force before it is accepted; feeding is refused meanwhile.
    assert_flags(th, 2, False, False, False)
    with pytest.raises(RuntimeError):
        cell.feed(p1_b)
    assert proposal.state.homing is not None and proposal.state.zero is None
    result = th.accept(proposal)
    assert result is proposal.result
    assert_flags(th, 3, True, False, False)
    assert result.model_dump(mode="json")["point"] == 3
    assert result.model_dump(mode="json")["quality"] == pytest.approx(
        {
            "p1_p2_m": 0.8,
            "p1_p3_m": math.hypot(0.3, 0.5),
            "angle_deg": math.degrees(math.atan2(0.5, 0.3)),
        },
        abs=1e-9,
    )
    pose = cell.out(p1_b)
    assert pose.frame == "homed"
    assert (pose.home_done, pose.zero_done, pose.teach_point_order) == (True, False, 3)


def test_stamp_and_seq_echo_the_sample_or_fall_back() -> None:
    cell = Cell()
    pose = cell.out(WORLD.raw(P1_C, R_P1, seq=41, stamp=1765700000.125))
    assert (pose.seq, pose.stamp) == (41, 1765700000.125)
    pose = cell.out(WORLD.raw(P1_C, R_P1))
    assert (pose.seq, pose.stamp) == (2, cell.now)  # the count of accepted samples, the clock
    assert cell.th.accepted == 2


def test_teach_while_homed_keeps_the_old_homing_until_the_new_p3() -> None:
    cell = Cell()
    cell.home(WORLD)
    # The base station moved: the user re-teaches with raw samples of the new room.
    probe = MOVED.raw((0.4, 0.1, -0.2), R_P2)
    old_p, old_r = WORLD.homed(probe)
    for point, (p, r) in enumerate(((P1_C, R_P1), (P2_C, R_P2)), start=1):
        assert cell.th.start_teach(cell.now) is None
        for s in still(MOVED, p, r)[:-1]:
            pose, _ = cell.feed(s)
            assert pose.home_done and pose.frame == "homed" and pose.waiting_for_avg
            assert pose.teach_point_order == (3 if point == 1 else point - 1)
        result = cell.ok(cell.window(still(MOVED, p, r)[-1:]))
        assert result.model_dump(mode="json")["point"] == point
        assert_flags(cell.th, point, True, False, False)
        pose = cell.out(probe)
        assert pose.home_done and pose.teach_point_order == point
        assert_output_pose(pose, old_p, old_r)
    old_state = cell.th.state
    proposal = cell.teach(still(MOVED, P3_C, R_P3))
    assert isinstance(proposal, Proposal)
    assert cell.th.state is old_state  # in force until the new homing is accepted
    assert_flags(cell.th, 2, True, False, False)
    cell.ok(proposal)
    assert_flags(cell.th, 3, True, False, False)
    new_p, new_r = MOVED.homed(probe)
    assert_output_pose(cell.out(probe), new_p, new_r)
    np.testing.assert_allclose(new_p, (0.4, 0.1, -0.2), atol=EXACT)


def test_zero_in_force_survives_a_reteach_until_p3_then_clears() -> None:
    cell = Cell()
    cell.home()
    cell.ok(cell.zero(still(WORLD, (0.2, 0.2, 0.2), R_P2)))
    probe = WORLD.raw((0.2, 0.2, 0.2), R_P2)
    assert_output_pose(cell.out(probe), (0, 0, 0), Rotation.identity())
    cell.ok(cell.teach(still(WORLD, P1_C, R_P1)))
    assert_flags(cell.th, 1, True, True, False)
    assert_output_pose(cell.out(probe), (0, 0, 0), Rotation.identity())
    cell.ok(cell.teach(still(WORLD, P2_C, R_P2)))
    cell.ok(cell.teach(still(WORLD, P3_C, R_P3)))
    assert_flags(cell.th, 3, True, False, False)
    assert_output_pose(cell.out(probe), (0.2, 0.2, 0.2), R_P2)


def test_rejected_p3_of_a_reteach_keeps_the_old_homing() -> None:
    cell = Cell()
    cell.home(WORLD)
    before = cell.th.state
    cell.ok(cell.teach(still(MOVED, P1_C, R_P1)))
    cell.ok(cell.teach(still(MOVED, P2_C, R_P2)))
    error_of(cell.teach(still(MOVED, (1.6, 0.0, 0.0), R_P3)), "collinear")
    assert cell.th.state is before
    assert_flags(cell.th, 2, True, False, False)
    probe = MOVED.raw((1.0, 2.0, 3.0), R_P3)
    p, r = WORLD.homed(probe)
    assert_output_pose(cell.out(probe), p, r)


# --- busy, reset -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("first", "second"),
    [("teach", "teach"), ("teach", "zero"), ("zero", "teach"), ("zero", "zero")],
)
def test_teach_or_zero_while_averaging_is_busy(first: str, second: str) -> None:
    cell = Cell()
    start = {"teach": cell.th.start_teach, "zero": cell.th.start_zero}
    assert start[first](cell.now) is None
    window = still(WORLD, P1_C, R_P1)
    cell.feed(window[0])
    refused = error_of(start[second](cell.now), "busy")
    assert refused.command == second
    assert ("teach P1" if first == "teach" else "zero") in refused.message
    # The running command is untouched and completes on its own window.
    pending = cell.th.pending
    assert pending is not None and (pending.command, pending.collected) == (first, 1)
    finished = cell.window(window[1:])
    assert cell.ok(finished).command == first


def test_load_while_averaging_is_busy() -> None:
    other = Cell()
    other.home()
    cell = Cell()
    assert cell.th.start_teach(cell.now) is None
    error_of(cell.th.load(other.th.state), "busy")
    assert_flags(cell.th, 0, False, False, True)
    assert cell.th.state == CalibrationState()


def test_reset_during_averaging_cancels_and_clears() -> None:
    cell = Cell()
    cell.home()
    cell.ok(cell.zero(still(WORLD, P2_C, R_P2)))
    cell.ok(cell.teach(still(WORLD, P1_C, R_P1)))  # a re-teach under way
    assert cell.th.start_teach(cell.now) is None
    cell.feed(WORLD.raw(P2_C, R_P2))
    cancelled, result = cell.th.reset()
    assert cancelled is not None
    error_of(cancelled, "cancelled")
    assert cancelled.command == "teach" and "P2" in cancelled.message
    assert result.ok and result.command == "reset"
    assert (result.home_done, result.zero_done, result.teach_point_order) == (False, False, 0)
    assert_flags(cell.th, 0, False, False, False)
    assert cell.th.state == CalibrationState()
    assert cell.th.pending is None
    s = WORLD.raw(P2_C, R_P2)
    assert_raw(cell.out(s), s)
    # The next teach starts a fresh sequence at P1.
    assert cell.ok(cell.teach(still(WORLD, P1_C, R_P1))).model_dump(mode="json")["point"] == 1


def test_reset_without_averaging_has_nothing_to_cancel() -> None:
    cell = Cell()
    cancelled, result = cell.th.reset()
    assert cancelled is None and result.ok


def test_reset_during_zero_cancels_the_zero() -> None:
    cell = Cell()
    assert cell.th.start_zero(cell.now) is None
    cancelled, _ = cell.th.reset()
    assert cancelled is not None and error_of(cancelled, "cancelled").command == "zero"


# --- degenerate points -----------------------------------------------------------------------


def _taught_p1(params: HomingParams | None = None) -> Cell:
    cell = Cell(params)
    cell.ok(cell.teach(still(WORLD, P1_C, R_P1)))
    return cell


def _taught_p2(params: HomingParams | None = None) -> Cell:
    cell = _taught_p1(params)
    cell.ok(cell.teach(still(WORLD, P2_C, R_P2)))
    return cell


def _assert_rejection_kept_state(cell: Cell, before: CalibrationState, order: int) -> None:
    assert cell.th.state is before
    assert_flags(cell.th, order, before.homing is not None, before.zero is not None, False)


@pytest.mark.parametrize("p2", [(0.0, 0.0, 0.0), (0.019, 0.0, 0.0), (0.0, 0.01, 0.01)])
def test_p2_on_p1_is_too_close_and_p2_can_be_retaught(p2: tuple[float, float, float]) -> None:
    cell = _taught_p1()
    before = cell.th.state
    rejected = error_of(cell.teach(still(WORLD, p2, R_P2, noise_m=1e-5)), "too_close")
    assert rejected.command == "teach" and "P2" in rejected.message
    _assert_rejection_kept_state(cell, before, 1)
    assert cell.ok(cell.teach(still(WORLD, P2_C, R_P2))).model_dump(mode="json")["point"] == 2
    cell.ok(cell.teach(still(WORLD, P3_C, R_P3)))
    assert_output_pose(cell.out(WORLD.raw((0.1, 0.2, 0.3), R_P3)), (0.1, 0.2, 0.3), R_P3)


@pytest.mark.parametrize(
    "p3",
    [
        (1.5, 0.0, 0.0),  # on the X axis beyond P2
        (0.4, 0.0, 0.0),  # between P1 and P2
        (-0.6, 0.0, 0.0),  # on the extension behind P1
        (-0.6, 0.0, 0.0 + 0.6 * math.tan(math.radians(4.9))),  # 4.9 deg off the line behind P1
        (0.5, 0.5 * math.tan(math.radians(4.9)), 0.0),  # 4.9 deg off the X axis
    ],
)
def test_p3_near_the_x_line_is_collinear(p3: tuple[float, float, float]) -> None:
    cell = _taught_p2()
    before = cell.th.state
    rejected = error_of(cell.teach(still(WORLD, p3, R_P3)), "collinear")
    assert "P3" in rejected.message
    _assert_rejection_kept_state(cell, before, 2)
    cell.ok(cell.teach(still(WORLD, P3_C, R_P3)))
    assert_flags(cell.th, 3, True, False, False)


@pytest.mark.parametrize(
    "p3", [(0.5, 0.5 * math.tan(math.radians(5.1)), 0.0), (-0.5, 0.0, 0.5 * math.tan(0.09))]
)
def test_p3_just_outside_the_angle_limit_is_accepted(p3: tuple[float, float, float]) -> None:
    cell = _taught_p2()
    proposal = cell.teach(still(WORLD, p3, R_P3))
    assert isinstance(proposal, Proposal)
    cell.ok(proposal)
    # The frame's X axis is still P1→P2 exactly; P3 only fixes the plane and the sign of Y.
    assert cell.th.state.homing is not None
    r = np.array(cell.th.state.homing.r_bc)
    p3_b = WORLD.raw(p3, R_P3).position
    np.testing.assert_allclose(r[:, 0], WORLD.r_bc.as_matrix()[:, 0], atol=EXACT)
    p3_c = r.T @ (np.asarray(p3_b) - WORLD.origin)
    assert abs(p3_c[2]) < EXACT and p3_c[1] > 0


def test_p3_too_close_to_p1() -> None:
    cell = _taught_p2()
    before = cell.th.state
    rejected = error_of(cell.teach(still(WORLD, (0.01, 0.01, 0.0), R_P3)), "too_close")
    assert "P3" in rejected.message
    _assert_rejection_kept_state(cell, before, 2)
    cell.ok(cell.teach(still(WORLD, P3_C, R_P3)))


def test_ten_mm_jump_in_a_window_is_moved() -> None:
    """A 10 mm step half-way puts every sample 5 mm (= |step|/2) from the mean."""
    cell = _taught_p1(HomingParams(avg_samples=N, max_spread_mm=4.0))
    before = cell.th.state
    window = still(WORLD, P2_C, R_P2)[:3] + still(WORLD, (0.81, 0.0, 0.0), R_P2)[:3]
    rejected = error_of(cell.teach(window), "moved")
    assert "5.00 mm" in rejected.message
    _assert_rejection_kept_state(cell, before, 1)
    assert cell.ok(cell.teach(still(WORLD, P2_C, R_P2))).model_dump(mode="json")["point"] == 2


@pytest.mark.parametrize("at", [1, N - 1])
def test_a_late_or_early_ten_mm_jump_is_moved_with_default_limits(at: int) -> None:
    """One sample 10 mm off lies 10 (N−1)/N mm from the mean, while the RMS is only
    10 √(N−1)/N mm (3.7 mm for N = 6, inside the 5 mm limit): the rule is on the peak."""
    cell = Cell(HomingParams(avg_samples=N))
    window = still(WORLD, P1_C, R_P1)
    window[at] = WORLD.raw((0.0, 0.0, 0.010), R_P1)
    rejected = error_of(cell.teach(window), "moved")
    peak_mm, rms_mm = 10.0 * (N - 1) / N, 10.0 * math.sqrt(N - 1) / N
    assert rms_mm < HomingParams().max_spread_mm < peak_mm
    assert f"{peak_mm:.2f} mm" in rejected.message and f"RMS {rms_mm:.2f} mm" in rejected.message
    assert_flags(cell.th, 0, False, False, False)


def test_twelve_mm_jump_is_moved_with_default_limits() -> None:
    cell = Cell(HomingParams(avg_samples=N))
    window = still(WORLD, P1_C, R_P1)[:3] + still(WORLD, (0.0, 0.012, 0.0), R_P1)[:3]
    error_of(cell.teach(window), "moved")
    assert_flags(cell.th, 0, False, False, False)


def test_orientation_jump_in_a_window_is_moved() -> None:
    cell = _taught_p1()
    before = cell.th.state
    turned = R_P2 * Rotation.from_euler("z", 10.0, degrees=True)
    window = still(WORLD, P2_C, R_P2)[:3] + still(WORLD, P2_C, turned)[:3]
    rejected = error_of(cell.teach(window), "moved")
    assert "turned" in rejected.message and "5.00 deg" in rejected.message
    _assert_rejection_kept_state(cell, before, 1)
    cell.ok(cell.teach(still(WORLD, P2_C, R_P2)))


def test_zero_window_that_moved_leaves_the_old_zero() -> None:
    cell = Cell()
    cell.ok(cell.zero(still(WORLD, P1_C, R_P1)))
    before = cell.th.state
    window = still(WORLD, P2_C, R_P2)[:3] + still(WORLD, (0.8, 0.02, 0.0), R_P2)[:3]
    assert error_of(cell.zero(window), "moved").command == "zero"
    assert cell.th.state is before


# --- timeout ---------------------------------------------------------------------------------


def test_timeout_by_tick() -> None:
    cell = _taught_p1()
    before = cell.th.state
    start = cell.now
    assert cell.th.start_teach(start, samples=5) is None
    cell.th.feed(WORLD.raw(P2_C, R_P2), start + 1.0)
    cell.th.feed(WORLD.raw(P2_C, R_P2), start + 2.0)
    assert cell.th.tick(start + 9.0) is None
    assert cell.th.tick(start + 10.0) is None  # the deadline itself is still in time
    timed_out = error_of(cell.th.tick(start + 10.001), "timeout")
    assert timed_out.command == "teach" and "2 of 5" in timed_out.message
    assert cell.th.tick(start + 20.0) is None
    _assert_rejection_kept_state(cell, before, 1)
    cell.now = start + 11.0
    assert cell.ok(cell.teach(still(WORLD, P2_C, R_P2))).model_dump(mode="json")["point"] == 2


def test_timeout_by_a_late_sample() -> None:
    cell = Cell(HomingParams(avg_samples=4, avg_timeout_s=2.0))
    start = cell.now
    assert cell.th.start_zero(start) is None
    cell.th.feed(WORLD.raw(P2_C, R_P2), start + 0.5)
    _pose, finished = cell.th.feed(WORLD.raw(P2_C, R_P2), start + 2.0)  # at the deadline: in time
    assert finished is None
    late = WORLD.raw(P2_C, R_P2)
    pose, finished = cell.th.feed(late, start + 2.5)
    timed_out = error_of(finished, "timeout")
    assert timed_out.command == "zero" and "2 of 4" in timed_out.message
    assert not pose.waiting_for_avg and not pose.zero_done
    assert_raw(pose, late)  # the late sample still gets its output
    assert_flags(cell.th, 0, False, False, False)


def test_per_call_timeout_override() -> None:
    cell = Cell()
    assert cell.th.start_teach(0.0, timeout_s=0.5) is None
    assert cell.th.tick(0.5) is None
    error_of(cell.th.tick(0.51), "timeout")
    for bad in (0.0, -1.0, math.nan, math.inf):
        error_of(cell.th.start_teach(0.0, timeout_s=bad), "bad_request")
        assert not cell.th.waiting_for_avg


# --- zero ------------------------------------------------------------------------------------


def test_zero_before_homing_works_on_the_raw_pose() -> None:
    cell = Cell()
    r_z = Rotation.from_euler("ZYX", [50.0, 5.0, -30.0], degrees=True)
    at = WORLD.raw((0.3, -0.2, 0.1), r_z)
    proposal = cell.zero(still(WORLD, (0.3, -0.2, 0.1), r_z, noise_m=1e-4, noise_rad=1e-3))
    assert isinstance(proposal, Proposal)
    assert proposal.state.zero is not None and proposal.state.zero.frame == "raw"
    result = cell.ok(proposal)
    assert_flags(cell.th, 0, False, True, False)
    d = result.model_dump(mode="json")
    np.testing.assert_allclose([d["p0"][k] for k in "xyz"], at.position, atol=EXACT)
    p0, r0 = np.asarray(at.position), rotation_of(at.orientation)
    pose = cell.out(at)
    assert pose.frame == "raw" and pose.zero_done and not pose.home_done
    assert_output_pose(pose, (0.0, 0.0, 0.0), Rotation.identity())
    for p, r in PROBES:
        s = WORLD.raw(p, r)
        assert_output_pose(
            cell.out(s), np.asarray(s.position) - p0, rotation_of(s.orientation) * r0.inv()
        )


def test_zero_after_homing_works_on_the_homed_pose() -> None:
    cell = Cell()
    cell.home()
    p0 = (0.5, 0.25, -0.1)
    r0 = Rotation.from_euler("ZYX", [-20.0, 30.0, 60.0], degrees=True)
    proposal = cell.zero(still(WORLD, p0, r0, noise_m=2e-4, noise_rad=2e-3, seed=5))
    assert isinstance(proposal, Proposal)
    assert proposal.state.homing is cell.th.state.homing
    result = cell.ok(proposal)
    assert cell.th.state.zero is not None and cell.th.state.zero.frame == "homed"
    assert_flags(cell.th, 3, True, True, False)
    d = result.model_dump(mode="json")
    assert_spread(d, expected_spread(N, 2e-4, 2e-3, 5))
    np.testing.assert_allclose([d["p0"][k] for k in "xyz"], p0, atol=EXACT)
    assert_output_pose(cell.out(WORLD.raw(p0, r0)), (0.0, 0.0, 0.0), Rotation.identity())
    for p, r in PROBES:
        assert_output_pose(cell.out(WORLD.raw(p, r)), np.subtract(p, p0), r * r0.inv())


def test_zero_during_the_first_sequence_is_cleared_by_the_homing() -> None:
    cell = _taught_p1()
    cell.ok(cell.zero(still(WORLD, P2_C, R_P2)))
    assert_flags(cell.th, 1, False, True, False)
    cell.ok(cell.teach(still(WORLD, P2_C, R_P2)))
    proposal = cell.teach(still(WORLD, P3_C, R_P3))
    assert isinstance(proposal, Proposal) and proposal.state.zero is None
    assert proposal.result.model_dump(mode="json")["zero_done"] is False
    cell.ok(proposal)
    assert_flags(cell.th, 3, True, False, False)
    assert_output_pose(cell.out(WORLD.raw(P2_C, R_P2)), P2_C, R_P2)


def test_zero_after_home_zeroes_the_orientation_at_p1() -> None:
    cell = Cell(HomingParams(avg_samples=N, zero_after_home=True))
    cell.ok(cell.zero(still(WORLD, P2_C, R_P2)))  # an earlier zero is replaced
    result = cell.home(noise_m=3e-4, noise_rad=1e-3)
    assert result.model_dump(mode="json")["zero_done"] is True
    assert "zeroed at P1" in result.message
    assert_flags(cell.th, 3, True, True, False)
    zero = cell.th.state.zero
    assert zero is not None and zero.frame == "homed" and zero.samples == N
    # Back at P1 in the same orientation: zero position, identity orientation.
    assert_output_pose(cell.out(WORLD.raw(P1_C, R_P1)), (0.0, 0.0, 0.0), Rotation.identity())
    # p0 = 0: positions are F_c's; orientations are relative to the P1 orientation.
    for p, r in PROBES:
        assert_output_pose(cell.out(WORLD.raw(p, r)), p, r * R_P1.inv())


def test_zero_after_home_false_clears_an_earlier_zero() -> None:
    cell = Cell()
    cell.home()
    cell.ok(cell.zero(still(WORLD, P2_C, R_P2)))
    assert cell.th.zero_done
    cell.home()
    assert_flags(cell.th, 3, True, False, False)
    assert_output_pose(cell.out(WORLD.raw(P2_C, R_P2)), P2_C, R_P2)


# --- proposal protocol -----------------------------------------------------------------------


def test_refused_homing_leaves_the_state_and_p3_can_be_retaught() -> None:
    cell = _taught_p2()
    before = cell.th.state
    proposal = cell.teach(still(WORLD, P3_C, R_P3))
    assert isinstance(proposal, Proposal)
    refused = cell.th.refuse(proposal, "save_failed", "cannot write calibration/vive1.json")
    assert refused.model_dump(mode="json") == {
        "ok": False,
        "command": "teach",
        "error": "save_failed",
        "message": "cannot write calibration/vive1.json",
    }
    _assert_rejection_kept_state(cell, before, 2)
    s = WORLD.raw(P3_C, R_P3)
    assert_raw(cell.out(s), s)
    assert cell.th.start_teach(cell.now) is None
    assert cell.th.pending is not None and cell.th.pending.point == 3
    cell.ok(cell.window(still(WORLD, P3_C, R_P3)))
    assert_flags(cell.th, 3, True, False, False)


def test_refused_zero_leaves_the_old_zero() -> None:
    cell = Cell()
    cell.home()
    cell.ok(cell.zero(still(WORLD, P2_C, R_P2)))
    before = cell.th.state
    proposal = cell.zero(still(WORLD, P3_C, R_P3))
    assert isinstance(proposal, Proposal)
    assert error_of(cell.th.refuse(proposal, "save_failed", "disk full"), "save_failed")
    assert cell.th.state is before
    assert_output_pose(cell.out(WORLD.raw(P2_C, R_P2)), (0.0, 0.0, 0.0), Rotation.identity())


def test_only_the_pending_proposal_can_be_accepted() -> None:
    cell = _taught_p2()
    proposal = cell.teach(still(WORLD, P3_C, R_P3))
    assert isinstance(proposal, Proposal)
    stranger = Proposal(proposal.state, proposal.result)
    with pytest.raises(RuntimeError):
        cell.th.accept(stranger)
    cell.th.accept(proposal)
    with pytest.raises(RuntimeError):
        cell.th.accept(proposal)  # only once
    with pytest.raises(RuntimeError):
        cell.th.refuse(proposal, "save_failed", "y")


# --- load ------------------------------------------------------------------------------------


def _homed_state(zero: bool = False, world: World = WORLD) -> CalibrationState:
    other = Cell()
    other.home(world)
    if zero:
        other.ok(other.zero(still(world, P2_C, R_P2)))
    return other.th.state


@pytest.mark.parametrize("zero", [False, True])
def test_load_of_a_consistent_state(zero: bool) -> None:
    state = _homed_state(zero)
    cell = _taught_p1()  # a sequence under way is dropped by the load
    result = cell.th.load(state)
    assert result.ok and result.command == "load"
    assert result.model_dump(exclude={"ok", "command", "message"}) == {
        "home_done": True,
        "zero_done": zero,
        "teach_point_order": 3,
    }
    assert_flags(cell.th, 3, True, zero, False)
    assert cell.th.state == state
    expected = (0.0, 0.0, 0.0) if zero else P2_C
    assert_output_pose(
        cell.out(WORLD.raw(P2_C, R_P2)), expected, Rotation.identity() if zero else R_P2
    )
    # After a load the next teach is P1 of a new sequence.
    assert cell.ok(cell.teach(still(WORLD, P1_C, R_P1))).model_dump(mode="json")["point"] == 1


def test_load_of_an_empty_state_and_of_a_raw_zero() -> None:
    cell = Cell()
    cell.home()
    assert cell.th.load(CalibrationState()).ok
    assert_flags(cell.th, 0, False, False, False)
    raw_zero = Cell()
    raw_zero.ok(raw_zero.zero(still(WORLD, P2_C, R_P2)))
    assert cell.th.load(raw_zero.th.state).ok
    assert_flags(cell.th, 0, False, True, False)
    assert_output_pose(cell.out(WORLD.raw(P2_C, R_P2)), (0.0, 0.0, 0.0), Rotation.identity())


def _inconsistent_states() -> dict[str, CalibrationState]:
    good = _homed_state(zero=True)
    assert isinstance(good.homing, Homing) and good.zero is not None
    r_bc = np.array(good.homing.r_bc)
    turned = r_bc @ Rotation.from_euler("z", 1.0, degrees=True).as_matrix()
    raw_zero = good.zero.model_copy(update={"frame": "raw"})
    homed_zero = ZeroOffset(
        frame="homed",
        position=Vector3(x=0.0, y=0.0, z=0.0),
        orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
        samples=1,
        spread_mm=0.0,
        spread_deg=0.0,
        rms_mm=0.0,
        rms_deg=0.0,
    )
    long_q = Quaternion(x=0.0, y=0.0, z=0.0, w=1.01)
    return {
        "r_bc_turned": good.model_copy(
            update={"homing": good.homing.model_copy(update={"r_bc": turned.tolist()})}
        ),
        "r_bc_scaled": good.model_copy(
            update={"homing": good.homing.model_copy(update={"r_bc": (1.01 * r_bc).tolist()})}
        ),
        "r_bc_transposed": good.model_copy(
            update={"homing": good.homing.model_copy(update={"r_bc": r_bc.T.tolist()})}
        ),
        "p3_swapped_side": good.model_copy(
            update={
                "homing": good.homing.model_copy(
                    update={"p3": good.homing.p3.model_copy(update={"position": _mirrored_p3()})}
                )
            }
        ),
        "raw_zero_with_homing": good.model_copy(update={"zero": raw_zero}),
        "homed_zero_without_homing": CalibrationState(homing=None, zero=homed_zero),
        "zero_not_unit": good.model_copy(
            update={"zero": good.zero.model_copy(update={"orientation": long_q})}
        ),
        "zero_position_huge": good.model_copy(
            update={
                "zero": good.zero.model_copy(update={"position": Vector3(x=1.7e308, y=0.0, z=0.0)})
            }
        ),
    }


def _mirrored_p3() -> Vector3:
    """P3 mirrored to the −Y side of the X axis (in F_b): the frame's Y and Z would flip."""
    p = WORLD.origin + WORLD.r_bc.apply(np.array([P3_C[0], -P3_C[1], P3_C[2]]))
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


@pytest.mark.parametrize("case", list(_inconsistent_states()))
def test_load_of_an_inconsistent_state_is_refused(case: str) -> None:
    bad = _inconsistent_states()[case]
    cell = Cell()
    cell.home(MOVED)
    cell.ok(cell.zero(still(MOVED, P3_C, R_P1)))
    before = cell.th.state
    outputs = snapshot(cell)
    refused = error_of(cell.th.load(bad), "invalid_file")
    assert refused.command == "load" and "inconsistent" in refused.message
    assert cell.th.state is before
    assert_flags(cell.th, 3, True, True, False)
    assert snapshot(cell) == outputs


# --- window sizes and signs ------------------------------------------------------------------


def test_per_call_samples_override() -> None:
    cell = Cell()
    result = cell.ok(cell.teach(still(WORLD, P1_C, R_P1, n=3), n=3))
    assert result.model_dump(mode="json")["samples"] == 3
    result = cell.ok(cell.teach(still(WORLD, P2_C, R_P2, n=1), n=1))
    assert result.model_dump(mode="json")["samples"] == 1
    proposal = cell.teach(still(WORLD, P3_C, R_P3, n=10), n=10)
    assert isinstance(proposal, Proposal) and isinstance(proposal.state.homing, Homing)
    assert proposal.state.homing.p3.samples == 10


@pytest.mark.parametrize("samples", [0, -1, MAX_WINDOW + 1])
def test_bad_sample_counts_are_bad_requests(samples: int) -> None:
    cell = Cell()
    for start in (cell.th.start_teach, cell.th.start_zero):
        refused = error_of(start(cell.now, samples=samples), "bad_request")
        assert str(samples) in refused.message
        assert_flags(cell.th, 0, False, False, False)


def test_the_largest_window_is_allowed() -> None:
    cell = Cell()
    assert MAX_WINDOW == 100_000
    assert cell.th.start_teach(cell.now, samples=MAX_WINDOW) is None
    assert cell.th.pending == Pending("teach", 1, 0, MAX_WINDOW)


def test_quaternion_sign_flips_do_not_change_the_mean() -> None:
    results = []
    for flip in (False, True):
        cell = Cell()
        for p, r in ((P1_C, R_P1), (P2_C, R_P2), (P3_C, R_P3)):
            window = still(WORLD, p, r, noise_m=1e-4, noise_rad=0.01, seed=11, flip=flip)
            if flip:
                assert any(s.orientation[0] < 0 for s in window)
            results.append(cell.ok(cell.teach(window)).model_dump(mode="json"))
        assert_output_pose(cell.out(WORLD.raw(P2_C, R_P2)), P2_C, R_P2)
    plain, flipped = results[:3], results[3:]
    for a, b in zip(plain, flipped, strict=True):
        for key in ("x", "y", "z", "w"):
            assert a["orientation_b"][key] == pytest.approx(b["orientation_b"][key], abs=1e-12)
        assert a["spread_deg"] == pytest.approx(b["spread_deg"], abs=1e-9)
        assert_spread(a, expected_spread(N, 1e-4, 0.01, 11))


# --- reply payloads --------------------------------------------------------------------------


def test_payload_of_ok_and_error_results() -> None:
    cell = Cell()
    p1 = cell.ok(cell.teach(still(WORLD, P1_C, R_P1))).model_dump(mode="json")
    assert p1["ok"] is True and p1["command"] == "teach" and "error" not in p1
    assert isinstance(p1["message"], str) and p1["message"]
    assert {"point", "samples", "spread_mm", "spread_deg"} <= p1.keys()
    assert (p1["point"], p1["samples"]) == (1, N)
    assert "quality" not in p1
    cell.ok(cell.teach(still(WORLD, P2_C, R_P2)))
    p3 = cell.ok(cell.teach(still(WORLD, P3_C, R_P3))).model_dump(mode="json")
    assert p3["ok"] is True and p3["point"] == 3
    assert set(p3["quality"]) == {"p1_p2_m", "p1_p3_m", "angle_deg"}
    assert (p3["home_done"], p3["zero_done"], p3["teach_point_order"]) == (True, False, 3)
    zero = cell.ok(cell.zero(still(WORLD, P2_C, R_P2))).model_dump(mode="json")
    assert zero["command"] == "zero" and zero["zero_done"] is True
    assert set(zero["p0"]) == {"x", "y", "z"} and set(zero["r0"]) == {"x", "y", "z", "w"}
    busy_cell = Cell()
    busy_cell.th.start_teach(0.0)
    busy = busy_cell.th.start_zero(0.0)
    assert busy is not None
    err = busy.model_dump(mode="json")
    assert err == {"ok": False, "command": "zero", "error": "busy", "message": err["message"]}
    assert err["message"].endswith("cancel it")
    for payload in (p1, p3, zero, err):
        assert json.loads(json.dumps(payload)) == payload  # plain JSON types only
