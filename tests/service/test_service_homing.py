"""`tracker-homing serve` against the simulator: homing, zeroing, load (CLI and Zenoh).

Ground truth: the simulator's hidden frame (``sim.truth``) never reaches the service, and
every pose is commanded in F_c, so a correct homing reads back the commanded pose. The
bounds are derived from the simulator's noise (sigma_p per axis, sigma_r per axis of the
rotation vector) and the window sizes; each test says how.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from support.service import (
    TEACH_POINTS,
    TEACH_ROTATIONS,
    Cell,
    Quat,
    Vec3,
    assert_pose,
    pose_check,
    scipy_rotation,
    served,
    taught_frame_sigma_rad,
)

N = 50  # samples per teach/zero window
K = 200  # homed samples compared per pose
NOISE_MM, NOISE_DEG = 0.3, 0.05
SP, SR = NOISE_MM * 1e-3, math.radians(NOISE_DEG)
SERVE = ["--avg-samples", str(N)]

# Poses (F_c, m; R_c,tr as w, x, y, z) where the homed output is compared to the truth.
CHECK_POSES: tuple[tuple[Vec3, Quat], ...] = (
    ((0.3, 0.2, 0.1), (0.8775825618903728, 0.0, 0.479425538604203, 0.0)),
    ((-0.1, 0.25, 0.3), (0.7071067811865476, 0.5, 0.5, 0.0)),
)


def _homed_at(cell: Cell, position: Vec3, q: Quat) -> list[dict[str, Any]]:
    first = cell.move(position, q)
    return cell.homed_after(K, first)


def test_reset_teach_teach_teach_matches_ground_truth(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        code, reply, _ = cell.cli("reset")
        assert code == 0 and reply["ok"] is True and reply["home_done"] is False, reply
        raw = cell.homed_after(1, cell.sim.samples_sent)[0]
        assert raw["frame"] == "raw" and raw["home_done"] is False

        replies = []
        for point, (p, q) in enumerate(zip(TEACH_POINTS, TEACH_ROTATIONS, strict=True), 1):
            cell.move(p, q)
            code, reply, err = cell.cli("teach")
            assert code == 0, (reply, err)
            assert reply["ok"] is True and reply["point"] == point and reply["samples"] == N
            # RMS distance of N noisy positions to their mean: sqrt(3) sigma_p (0.52 mm).
            assert 0.7 < reply["rms_mm"] / (math.sqrt(3) * NOISE_MM) < 1.3, reply
            assert 0.7 < reply["rms_deg"] / (math.sqrt(3) * NOISE_DEG) < 1.3, reply
            # The peak: at least the RMS, and below 6 sigma (a chi-3 draw beyond it: p < 1e-7).
            assert reply["rms_mm"] <= reply["spread_mm"] < 6.0 * NOISE_MM, reply
            assert reply["rms_deg"] <= reply["spread_deg"] < 6.0 * NOISE_DEG, reply
            replies.append(reply)
        p1_p2, p1_p3 = (float(np.linalg.norm(TEACH_POINTS[i])) for i in (1, 2))
        quality = replies[2]["quality"]
        assert abs(quality["p1_p2_m"] - p1_p2) < 1e-3 and abs(quality["p1_p3_m"] - p1_p3) < 1e-3
        assert abs(quality["angle_deg"] - math.degrees(math.atan2(0.4, 0.2))) < 0.1
        status = cell.status()
        assert status["home_done"] is True and status["teach_point_order"] == 3
        assert status["frame"] == "homed" and status["zero_done"] is False
        saved = json.loads((tmp_path / "vive1.json").read_text())
        assert saved["homing"]["r_bc"] == cell.calibration()["homing"]["r_bc"]

        # Error of the mean of K homed samples, per axis (see taught_frame_sigma_rad):
        #   position: sample noise sigma_p^2/K + P1 window sigma_p^2/N + (r * sigma_theta)^2,
        #   rotation: sigma_r^2/K + sigma_theta^2 (the frame error rotates the output).
        sigma_theta = taught_frame_sigma_rad(NOISE_MM, N)
        for position, q in CHECK_POSES:
            docs = _homed_at(cell, position, q)
            assert all(d["frame"] == "homed" and d["home_done"] for d in docs)
            r = float(np.linalg.norm(position))
            sigma_p = math.sqrt(SP**2 / K + SP**2 / N + (r * sigma_theta) ** 2)
            sigma_r = math.sqrt(SR**2 / K + sigma_theta**2)
            check = pose_check(docs, position, scipy_rotation(q))
            print(
                f"homed vs truth at {position}: {check.position_mm:.4f} mm, "
                f"{check.rotation_deg:.5f} deg (limit {3e3 * math.sqrt(3) * sigma_p:.4f} mm, "
                f"{3 * math.sqrt(3) * math.degrees(sigma_r):.5f} deg)"
            )
            assert_pose(check, sigma_p, sigma_r, noise_mm=NOISE_MM, noise_deg=NOISE_DEG)
            # The other representations of the same pose agree with the quaternion.
            doc = docs[0]
            o = doc["orientation"]
            rot = Rotation.from_quat([o["x"], o["y"], o["z"], o["w"]])
            assert o["w"] >= 0.0
            assert np.allclose(doc["rotmat"], rot.as_matrix(), atol=1e-9)
            assert np.allclose(doc["zyx_deg"], rot.as_euler("ZYX", degrees=True), atol=1e-6)


def test_zero_reads_zero_then_offsets_in_cell_axes(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        cell.home()
        p0, q0 = CHECK_POSES[0]
        cell.move(p0, q0)
        code, reply, err = cell.cli("zero")
        assert code == 0 and reply["zero_done"] is True and reply["samples"] == N, (reply, err)
        assert cell.status()["zero_done"] is True
        assert json.loads((tmp_path / "vive1.json").read_text())["zero"] is not None

        # At the zeroing pose the frame error cancels (the same frame maps both): the error
        # is the sample noise mean (K) minus the zero window's mean (N).
        docs = _homed_at(cell, p0, q0)
        assert all(d["zero_done"] for d in docs)
        check = pose_check(docs, (0.0, 0.0, 0.0), Rotation.identity())
        print(f"after zero: {check.position_mm:.4f} mm, {check.rotation_deg:.5f} deg from 0/I")
        both = math.sqrt(1 / K + 1 / N)
        assert_pose(check, SP * both, SR * both, noise_mm=NOISE_MM, noise_deg=NOISE_DEG)

        # Elsewhere: p - p0 in F_c axes and R R0^T; the frame error acts on the lever
        # |p - p0| and, conjugating R R0^T, at most twice on the rotation.
        p, q = CHECK_POSES[1]
        docs = _homed_at(cell, p, q)
        lever = float(np.linalg.norm(np.subtract(p, p0)))
        sigma_theta = taught_frame_sigma_rad(NOISE_MM, N)
        sigma_p = math.sqrt((SP * both) ** 2 + (lever * sigma_theta) ** 2)
        sigma_r = math.sqrt((SR * both) ** 2 + (2 * sigma_theta) ** 2)
        expected = scipy_rotation(q) * scipy_rotation(q0).inv()
        check = pose_check(docs, np.subtract(p, p0).tolist(), expected)
        assert_pose(check, sigma_p, sigma_r, noise_mm=NOISE_MM, noise_deg=NOISE_DEG)


def test_zero_after_home_reads_zero_at_p1(tmp_path: Path) -> None:
    with served(tmp_path, [*SERVE, "--zero-after-home"]) as cell:
        replies = cell.home()
        assert replies[-1]["zero_done"] is True
        status = cell.status()
        assert status["home_done"] is True and status["zero_done"] is True
        assert status["parameters"]["zero_after_home"] is True

        # Back at P1 in P1's orientation: p0 = 0 and R0 is P1's averaged orientation, so the
        # error is the noise mean (K) minus P1's window mean (N), as for a zero.
        docs = _homed_at(cell, TEACH_POINTS[0], TEACH_ROTATIONS[0])
        check = pose_check(docs, (0.0, 0.0, 0.0), Rotation.identity())
        print(f"zero_after_home at P1: {check.position_mm:.4f} mm, {check.rotation_deg:.5f} deg")
        both = math.sqrt(1 / K + 1 / N)
        assert_pose(check, SP * both, SR * both, noise_mm=NOISE_MM, noise_deg=NOISE_DEG)

        # At P2 in P2's orientation: position P2 in F_c, rotation R2 R1^T.
        docs = _homed_at(cell, TEACH_POINTS[1], TEACH_ROTATIONS[1])
        sigma_theta = taught_frame_sigma_rad(NOISE_MM, N)
        lever = float(np.linalg.norm(TEACH_POINTS[1]))
        sigma_p = math.sqrt((SP * both) ** 2 + (lever * sigma_theta) ** 2)
        sigma_r = math.sqrt((SR * both) ** 2 + (2 * sigma_theta) ** 2)
        expected = scipy_rotation(TEACH_ROTATIONS[1]) * scipy_rotation(TEACH_ROTATIONS[0]).inv()
        check = pose_check(docs, TEACH_POINTS[1], expected)
        assert_pose(check, sigma_p, sigma_r, noise_mm=NOISE_MM, noise_deg=NOISE_DEG)


def _same_pose(a: dict[str, Any], b: dict[str, Any], tol: float = 1e-9) -> bool:
    return (
        a["frame"] == b["frame"]
        and np.allclose(
            [a["position"][k] for k in "xyz"], [b["position"][k] for k in "xyz"], 0, tol
        )
        and np.allclose(
            [a["orientation"][k] for k in "xyzw"], [b["orientation"][k] for k in "xyzw"], 0, tol
        )
        and np.allclose(a["rotmat"], b["rotmat"], 0, tol)
    )


def test_load_after_reset_restores_the_files_homing(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        cell.home()
        cell.move(*CHECK_POSES[0])
        cell.sim.pause()
        payloads = cell.draw(50)  # the same raw samples, sent three times
        homed = cell.burst(payloads)
        assert all(d["frame"] == "homed" for d in homed)

        code, reply, _ = cell.cli("reset")
        assert code == 0 and reply["home_done"] is False and reply["teach_point_order"] == 0
        raw = cell.burst(payloads)
        for doc, payload in zip(raw, payloads, strict=True):
            sent = json.loads(payload)
            assert doc["frame"] == "raw" and doc["home_done"] is False
            assert [doc["position"][k] for k in "xyz"] == [sent["position"][k] for k in "xyz"]
        assert (tmp_path / "vive1.json").exists(), "reset must not touch the file"

        code, reply, err = cell.cli("load")
        assert code == 0 and reply["home_done"] is True, (reply, err)
        loaded = cell.burst(payloads)
        assert all(_same_pose(a, b) for a, b in zip(homed, loaded, strict=True))
        saved = json.loads((tmp_path / "vive1.json").read_text())
        assert cell.calibration()["homing"] == saved["homing"]
