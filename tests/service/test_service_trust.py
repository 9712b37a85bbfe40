"""Keeping the frame true through Zenoh (contract §9): verify, and a reference tracker that
watches or compensates a bumped base station, against a real service process.

One simulated cell (:class:`SimulatedCell`) holds vive1 and, where a reference is used, ref1
fixed at ``REF_C``, on one hidden base frame F_b. "Bumping a base station" moves that F_b:
rotated about its origin by ``BUMP_DEG`` of yaw, then shifted by ``BUMP_MM``. The expected
figures are computed here from the simulator's hidden truth with scipy, never taken from
the service.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from scipy.spatial.transform import Rotation

from support.service import ServiceProcess, gather
from support.sessions import Collector, get_json, open_session, wait_until
from tracker_homing.sim.simulator import BaseOffset, SimulatedCell
from tracker_homing.wire import ros2_messages as ros

FloatArray = npt.NDArray[np.float64]
N = 50  # samples per window
NOISE_MM = 0.3
TEACH = [(0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.2, 0.4, 0.0)]
REF_C = (0.8, 0.1, 0.0)
BUMP_MM = (20.0, 0.0, 0.0)
BUMP_DEG = (0.0, 0.0, 2.0)  # roll, pitch, yaw
WAIT_S = 20.0


@dataclass
class Rig:
    """A served cell: the service, the test's session, the simulated cell, homed poses."""

    service: ServiceProcess
    session: Any
    cell: SimulatedCell
    homed: Collector

    def command(self, name: str, params: str = "") -> tuple[bool, Any]:
        key = f"tracker/vive1/cmd/{name}" + (f"?{params}" if params else "")
        replies = get_json(self.session, key, timeout_s=WAIT_S)
        assert len(replies) == 1, replies
        return replies[0]

    def status(self) -> dict[str, Any]:
        return self.tracker_status("vive1")

    def tracker_status(self, tracker: str) -> dict[str, Any]:
        replies = get_json(self.session, f"tracker/{tracker}/status", timeout_s=5.0)
        assert replies and replies[0][0], replies
        doc: dict[str, Any] = replies[0][1]
        return doc

    def goto(self, p_c: tuple[float, float, float]) -> list[dict[str, Any]]:
        """Moves vive1 to ``p_c`` (identity orientation) and returns N homed poses of it."""
        sim = self.cell.trackers["vive1"]
        sim.move_to(p_c)
        first = sim.samples_sent
        return gather(self.homed, lambda d: d["seq"] >= first, N, what="homed poses")

    def home(self) -> None:
        for p in TEACH:
            self.goto(p)
            ok, reply = self.command("teach")
            assert ok, reply
        assert reply["point"] == 3

    def bump(self, offset: BaseOffset) -> None:
        """Moves F_b; returns once vive1's samples reflect it."""
        first = self.cell.move_base(offset)["vive1"]
        gather(self.homed, lambda d: d["seq"] >= first, 1, what="a pose of the moved base")

    def p_b(self, p_c: tuple[float, float, float]) -> FloatArray:
        """Where a point of F_c is in the (moved) F_b now, noise-free [m]."""
        truth = self.cell.base.truth
        p_b: FloatArray = np.array(truth.p_bc) + np.array(truth.r_bc) @ np.array(p_c)
        return p_b


@contextlib.contextmanager
def rig(folder: Path, trackers: list[str], *args: str) -> Iterator[Rig]:
    serve_args = [a for t in trackers for a in ("--tracker", t)]
    serve_args += ["--avg-samples", str(N), *args]
    with (
        ServiceProcess(folder, serve_args) as service,
        open_session("client", connect=[service.endpoint]) as session,
    ):
        cell = SimulatedCell(session, trackers, rate_hz=500.0, noise_mm=NOISE_MM, seed=3)
        if "ref1" in trackers:
            cell.trackers["ref1"].move_to(REF_C)
        with Collector(session, "tracker/vive1/homed") as homed, cell:
            homed.wait_for(1, WAIT_S)
            if "ref1" in trackers:  # the service has a full window of ref1 before any teach
                with Collector(session, "tracker/ref1/homed") as ref_poses:
                    ref_poses.wait_for(N + 1, WAIT_S)
            yield Rig(service, session, cell, homed)


def _bump() -> BaseOffset:
    return BaseOffset(translate_mm=BUMP_MM, rotate_deg=BUMP_DEG)


def _moved_by_bump(p_b: FloatArray) -> FloatArray:
    """Where the bump puts a point of F_b (rotated about F_b's origin, then shifted) [m]."""
    roll, pitch, yaw = BUMP_DEG
    r_d = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True)
    moved: FloatArray = r_d.apply(p_b) + np.array(BUMP_MM) / 1000.0
    return moved


def _settled(status: dict[str, Any], expected_mm: float) -> dict[str, Any] | None:
    """The status once REF's mean shows the whole bump: its window is past the move (the
    mean of 0.3 mm noise over N samples is then well within 0.5 mm and 0.05 deg)."""
    ref = status["reference"]
    if ref["state"] != "drifted" or ref["drift_mm"] is None:
        return None
    whole = abs(ref["drift_mm"] - expected_mm) < 0.5 and abs(ref["drift_deg"] - BUMP_DEG[2]) < 0.05
    return status if whole else None


def test_verify_at_the_taught_points_then_after_a_bump(tmp_path: Path) -> None:
    with rig(tmp_path, ["vive1"]) as r:
        r.home()
        # Two independent window means differ by sigma * sqrt(2/N) per axis: a 3-sigma bound.
        bound_mm = 3.0 * math.sqrt(3.0) * NOISE_MM * math.sqrt(2.0 / N)
        for point, p_c in enumerate(TEACH, 1):
            r.goto(p_c)
            ok, reply = r.command("verify", f"point={point}")
            assert ok and reply["within_tolerance"], reply
            assert reply["deviation_mm"] < bound_mm, (reply, bound_mm)
        truth_r_bc = np.array(r.cell.base.truth.r_bc)
        before = {p: r.p_b(p) for p in TEACH}
        r.bump(_bump())
        for point, p_c in enumerate(TEACH, 1):
            r.goto(p_c)
            ok, reply = r.command("verify", f"point={point}")
            assert ok, reply
            expected_c_mm = truth_r_bc.T @ (r.p_b(p_c) - before[p_c]) * 1000.0
            got = np.array([reply["deviation_c_mm"][k] for k in "xyz"])
            np.testing.assert_allclose(got, expected_c_mm, atol=1.0)  # noise and taught frame
            assert reply["deviation_mm"] > 15.0 and reply["within_tolerance"] is False
        assert r.status()["verify"]["point"] == 3


def test_watch_mode_reports_a_bumped_base_and_invalidates_poses(tmp_path: Path) -> None:
    with rig(tmp_path, ["vive1", "ref1"], "--reference-tracker", "ref1") as r:
        r.home()
        status = r.status()
        assert status["reference"]["state"] == "ok", status["reference"]
        assert status["reference"]["drift_mm"] < 0.5 and status["frame_valid"] is True
        ref_before = r.p_b(REF_C)
        r.bump(_bump())
        expected_mm = float(np.linalg.norm(_moved_by_bump(ref_before) - ref_before)) * 1000.0
        drifted = wait_until(  # REF's window holds only samples after the bump
            lambda: _settled(r.status(), expected_mm),
            WAIT_S,
            0.05,
            f"the reference to see the whole bump ({expected_mm:.1f} mm, {BUMP_DEG[2]} deg)",
        )
        assert isinstance(drifted, dict)
        assert drifted["frame_valid"] is False and drifted["last_error"]["error"] == "frame_drift"
        assert all(p["frame_valid"] is False for p in r.goto((0.1, 0.1, 0.0)))
        r.bump(BaseOffset())  # the base station back where it was
        wait_until(
            lambda: r.status()["reference"]["state"] == "ok" or None,
            WAIT_S,
            0.05,
            "the reference back within the limits",
        )
        assert all(p["frame_valid"] for p in r.goto((0.1, 0.1, 0.0)))


def test_compensate_mode_keeps_poses_in_the_cell_frame_after_a_bump(tmp_path: Path) -> None:
    args = ["--reference-tracker", "ref1", "--reference-mode", "compensate"]
    with rig(tmp_path, ["vive1", "ref1"], *args) as r:
        r.home()
        truth = r.cell.base.truth
        taught_r_bc, taught_p1 = np.array(truth.r_bc), np.array(truth.p_bc)
        ref_before = r.p_b(REF_C)
        r.bump(_bump())
        expected_mm = float(np.linalg.norm(_moved_by_bump(ref_before) - ref_before)) * 1000.0
        wait_until(
            lambda: _settled(r.status(), expected_mm),
            WAIT_S,
            0.05,
            "the correction of the whole bump in force",
        )
        for probe in [(0.3, 0.2, 0.1), (-0.4, 0.6, 0.0)]:
            poses = r.goto(probe)
            mean = np.mean([[p["position"][k] for k in "xyz"] for p in poses], axis=0)
            error_mm = float(np.linalg.norm(mean - np.array(probe))) * 1000.0
            rotations = Rotation.from_quat(
                [[p["orientation"][k] for k in "xyzw"] for p in poses]
            ).mean()
            assert error_mm < 1.0, (probe, error_mm)
            assert math.degrees(rotations.magnitude()) < 0.1
            assert all(p["frame_valid"] for p in poses)
            # Without the correction the same raw samples would be this far off.
            uncorrected = taught_r_bc.T @ (r.p_b(probe) - taught_p1)
            assert float(np.linalg.norm(uncorrected - np.array(probe))) * 1000.0 > 15.0
        status = r.status()
        assert status["reference"]["state"] == "drifted" and status["last_error"] is None
        assert status["reference"]["correction"]["rotation_deg"] == pytest.approx(2.0, abs=0.05)


def test_ros2_publishes_no_pose_while_the_frame_is_not_valid(tmp_path: Path) -> None:
    """A ROS message has no frame_valid flag: the node leaves those poses out, and
    /diagnostics says why; poses come back with the reference."""
    args = ["--reference-tracker", "ref1", "--ros2", "--ros2-domain", "0"]
    pose_key = ros.data_key(
        0, ros.Endpoint("MP", "/tracker_homing/vive1/pose", ros.POSE_STAMPED, ros.Qos())
    )
    diagnostics_key = ros.data_key(
        0, ros.Endpoint("MP", "/diagnostics", ros.DIAGNOSTIC_ARRAY, ros.Qos())
    )
    with rig(tmp_path, ["vive1", "ref1"], *args) as r:
        r.home()
        with (
            Collector(r.session, pose_key) as ros_poses,
            Collector(r.session, diagnostics_key) as diagnostics,
        ):
            ros_poses.wait_for(1, WAIT_S)
            ref_before = r.p_b(REF_C)
            r.bump(_bump())
            expected_mm = float(np.linalg.norm(_moved_by_bump(ref_before) - ref_before)) * 1000.0
            wait_until(lambda: _settled(r.status(), expected_mm), WAIT_S, 0.05, "the drift")
            invalid = r.goto((0.1, 0.1, 0.0))
            assert all(p["frame_valid"] is False for p in invalid)
            start = diagnostics.count

            def says_invalid(item: Any) -> bool:
                message: Any = ros.TYPESTORE.deserialize_cdr(item.payload, ros.DIAGNOSTIC_ARRAY)
                return any(
                    s.hardware_id == "vive1" and s.level == ros.ERROR
                    and s.message.startswith("homed frame not valid: reference ref1 drifted")
                    for s in message.status
                )  # fmt: skip

            diagnostics.wait_for_match(says_invalid, WAIT_S, start=start, what="an ERROR")
            r.bump(BaseOffset())
            wait_until(
                lambda: r.status()["reference"]["state"] == "ok" or None, WAIT_S, 0.05, "back"
            )
            valid = r.goto((0.2, 0.1, 0.0))
            last = ros.ros_time(valid[-1]["stamp"])

            def stamp(item: Any) -> tuple[int, int]:
                message: Any = ros.TYPESTORE.deserialize_cdr(item.payload, ros.POSE_STAMPED)
                return (message.header.stamp.sec, message.header.stamp.nanosec)

            ros_poses.wait_for_match(lambda item: stamp(item) == last, WAIT_S, what="the last")
            published = {stamp(item) for item in ros_poses.items()}
        assert published.isdisjoint(ros.ros_time(p["stamp"]) for p in invalid)
        assert {ros.ros_time(p["stamp"]) for p in valid} <= published


def _teach_reply(r: Rig, p_c: tuple[float, float, float]) -> tuple[bool, Any]:
    r.goto(p_c)
    return r.command("teach")


def test_a_base_bumped_during_teaching_refuses_the_next_point(tmp_path: Path) -> None:
    """Issue 19 defect 1: teach P1, bump the base 20 mm, teach P2: refused ``reference_moved``
    (the sequence is discarded); taught again from P1 in the moved base, the homing is true."""
    with rig(tmp_path, ["vive1", "ref1"], "--reference-tracker", "ref1") as r:
        ok, reply = _teach_reply(r, TEACH[0])
        assert ok and reply["point"] == 1, reply
        r.bump(BaseOffset(translate_mm=BUMP_MM))
        ok, reply = _teach_reply(r, TEACH[1])
        assert not ok and reply["error"] == "reference_moved", reply
        assert "teach again from P1" in reply["message"], reply
        # The drift is the distance between two window means of ref1 (at P1 and at P2), each
        # off by N(0, (noise / sqrt(N))^2) per axis: which samples fall in a window depends on
        # the timing, so a 3-sigma bound on the difference (sphere through the box corners)
        # plus the message's rounding to 0.1 mm, not one printed figure.
        moved = re.search(r"moved (\d+\.\d) mm", reply["message"])
        assert moved is not None, reply
        bound_mm = 3.0 * math.sqrt(3.0) * NOISE_MM * math.sqrt(2.0 / N) + 0.05
        assert abs(float(moved[1]) - BUMP_MM[0]) <= bound_mm, (reply, bound_mm)
        status = r.status()
        assert status["teach_point_order"] == 0 and status["home_done"] is False, status
        for point, p_c in enumerate(TEACH, 1):
            ok, reply = _teach_reply(r, p_c)
            assert ok and reply["point"] == point, reply
        probe = (0.1, 0.2, 0.05)  # true F_c position [m]
        poses = r.goto(probe)
        mean = np.mean([[p["position"][k] for k in "xyz"] for p in poses], axis=0)
        assert float(np.linalg.norm(mean - np.array(probe))) * 1000.0 < 1.0
        assert all(p["frame_valid"] for p in poses)
        assert r.status()["reference"]["state"] == "ok"


def test_a_reference_not_tracked_at_p3_refuses_it(tmp_path: Path) -> None:
    """Issue 19 defect 2: ref1 silent when P3 completes: refused ``reference_lost``, P3 is
    taught again once ref1 streams, and a later bump is flagged."""
    with rig(tmp_path, ["vive1", "ref1"], "--reference-tracker", "ref1") as r:
        for p_c in TEACH[:2]:
            ok, reply = _teach_reply(r, p_c)
            assert ok, reply
        ref_sim = r.cell.trackers["ref1"]
        ref_sim.pause()
        wait_until(
            lambda: r.tracker_status("ref1")["tracking"] == "lost" or None,
            WAIT_S,
            0.05,
            "ref1 lost",
        )
        ok, reply = _teach_reply(r, TEACH[2])
        assert not ok and reply["error"] == "reference_lost", reply
        assert "ref1 is not tracked" in reply["message"] and "teach P3 again" in reply["message"]
        status = r.status()
        assert status["teach_point_order"] == 2 and status["home_done"] is False, status
        first = ref_sim.samples_sent
        ref_sim.resume()
        wait_until(  # a full window of ref1 (N samples) after it came back, and some
            lambda: ref_sim.samples_sent >= first + 2 * N or None, WAIT_S, 0.01, "ref1 back"
        )
        ok, reply = _teach_reply(r, TEACH[2])
        assert ok and reply["point"] == 3, reply
        status = r.status()
        assert status["reference"]["state"] == "ok" and status["frame_valid"] is True
        r.bump(_bump())
        wait_until(
            lambda: r.status()["frame_valid"] is False or None, WAIT_S, 0.05, "the bump flagged"
        )


@pytest.mark.parametrize("mode", ["watch", "compensate"])
def test_the_frame_does_not_flap_with_the_base_moved_by_the_limit(
    tmp_path: Path, mode: str
) -> None:
    """Issue 19 defect 3: the base moved by exactly the limit (3 mm) with the simulator's
    noise: over 10 s the status changes at most twice, and the homed poses' frame_valid at
    most twice (before the hysteresis this rig saw 56 status changes in either mode)."""
    # A long loss timeout: a stall of this loaded test machine is no loss (a change of its own).
    args = ["--reference-tracker", "ref1", "--reference-mode", mode, "--loss-timeout-s", "5"]
    with rig(tmp_path, ["vive1", "ref1"], *args) as r:
        r.home()
        assert r.status()["reference"]["state"] == "ok"
        with (
            Collector(r.session, "tracker/vive1/status") as statuses,
            Collector(r.session, "tracker/vive1/homed") as homed,
        ):
            r.bump(BaseOffset(translate_mm=(3.0, 0.0, 0.0)))
            end = time.monotonic() + 10.0
            while (left := end - time.monotonic()) > 0:  # the whole 10 s: count what happens
                with contextlib.suppress(AssertionError):
                    statuses.wait_for(statuses.count + 1, left)
            changes = [doc["reference"]["state"] for doc in statuses.values()]
            drift_errors = sum(
                1
                for doc in statuses.values()
                if (doc["last_error"] or {}).get("error") == "frame_drift"
                and doc["reference"]["state"] == "drifted"
            )
            flags = [pose["frame_valid"] for pose in homed.values()]
        assert len(changes) <= 2, changes
        assert drift_errors <= 1
        assert len(flags) > 1000  # 10 s at 500 Hz
        flips = sum(1 for a, b in itertools.pairwise(flags) if a != b)
        assert flips <= 2, flips
        drift_mm = r.status()["reference"]["drift_mm"]
        assert drift_mm == pytest.approx(3.0, abs=0.3)  # the base is at the limit indeed
