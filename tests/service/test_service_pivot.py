"""Pivot calibration of a tool tip against a real service (contract §10): `cmd/pivot`,
`tracker-homing pivot`, `tracker-homing tool [--clear]`, and homing with the tip.

The simulator carries a tool whose tip TIP_M (in the tracker frame) is the point it is told
to move; `wobble` turns it about that tip. Expected values come from the simulator's truth
(its hidden frame and TIP_M) and from the noise it injects, never from the service.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from support.service import TEACH_POINTS, Cell, ServiceProcess, open_cell, served

TIP_M = (0.015, -0.02, 0.16)
PIVOT_N = 400
AVG_N = 20
NOISE_MM, NOISE_DEG = 0.3, 0.05
DIVOT_C = (0.1, 0.2, 0.05)
HOLD = (0.9659258262890683, 0.0, 0.2588190451025208, 0.0)  # 30 deg about y


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[Cell]:
    args = ["--avg-samples", str(AVG_N), "--pivot-samples", str(PIVOT_N)]
    with served(tmp_path, args, noise_mm=NOISE_MM, noise_deg=NOISE_DEG, tip_offset_m=TIP_M) as cell:
        yield cell


def _wobble(cell: Cell, tilt_deg: float) -> None:
    """The tip in the divot, the tracker turning about it (two rounds per window)."""
    cell.move(DIVOT_C, HOLD)
    cell.sim.wobble(tilt_deg, period_s=PIVOT_N / cell.sim.rate_hz / 2.0)


def _truth_rms_mm() -> float:
    """The RMS residual of the TRUE tip and divot under the simulator's noise: per sample
    n_p + R (Exp(n_r) − I) t, i.e. E = 3 σ_p² + 2 σ_r² |t|² (n_r isotropic, small)."""
    sigma_p, sigma_r = NOISE_MM * 1e-3, math.radians(NOISE_DEG)
    return math.sqrt(3.0 * sigma_p**2 + 2.0 * sigma_r**2 * float(np.dot(TIP_M, TIP_M))) * 1e3


def _vector(doc: dict[str, float]) -> np.ndarray:
    return np.array([doc["x"], doc["y"], doc["z"]])


def test_a_pivot_finds_the_tip_and_then_homing_teaches_the_tip(cell: Cell, tmp_path: Path) -> None:
    _wobble(cell, 30.0)
    code, doc, err = cell.cli("pivot")
    assert code == 0, err
    assert doc["ok"] is True and doc["command"] == "pivot" and doc["samples"] == PIVOT_N
    tip_error_m = float(np.linalg.norm(_vector(doc["tip_offset_m"]) - TIP_M))
    assert tip_error_m < 0.5e-3, doc
    assert doc["rms_mm"] == pytest.approx(_truth_rms_mm(), rel=0.2)
    assert doc["rotation_range_deg"] == pytest.approx(60.0, abs=1.0)  # ±30° plus the noise
    truth = cell.sim.truth
    divot_b = np.array(truth.p_bc) + np.array(truth.r_bc) @ DIVOT_C
    assert float(np.linalg.norm(_vector(doc["pivot_b"]) - divot_b)) < 0.5e-3

    # Saved in the calibration file, in force, and what cmd/tool returns.
    on_disk = json.loads(next(tmp_path.rglob("vive1.json")).read_text())
    assert on_disk["tool"]["tip_offset_m"] == doc["tip_offset_m"]
    assert cell.calibration()["tool"] == on_disk["tool"]
    ok, tool = cell.command("tool")
    assert ok and tool["tool"]["tip_offset_m"] == doc["tip_offset_m"] and not tool["cleared"]

    # Homing with the tip: each taught point is where the TIP was (the simulator's truth).
    replies = cell.home()
    window_sigma_m = math.sqrt(
        (NOISE_MM * 1e-3) ** 2 + (math.radians(NOISE_DEG) * np.linalg.norm(TIP_M)) ** 2
    )
    bound_m = tip_error_m + 5.0 * math.sqrt(3.0) * window_sigma_m / math.sqrt(AVG_N)
    for reply, p_c in zip(replies, TEACH_POINTS, strict=True):
        expected_b = np.array(truth.p_bc) + np.array(truth.r_bc) @ p_c
        assert float(np.linalg.norm(_vector(reply["position_b"]) - expected_b)) < bound_m

    # The homed output is the tip's: at P1 in another orientation it reads about 0, where
    # the tracker's origin is 160 mm away.
    first = cell.move(TEACH_POINTS[0], (0.7071067811865476, 0.7071067811865476, 0.0, 0.0))
    [pose] = cell.homed_after(1, first)
    assert pose["frame"] == "homed"
    assert float(np.linalg.norm(_vector(pose["position"]))) < 2e-3, pose

    # reset forgets homing and zero, not the tool.
    ok, reset = cell.command("reset")
    assert ok and reset["home_done"] is False
    ok, tool = cell.command("tool")
    assert ok and tool["tool"] is not None


def test_a_window_with_five_degrees_of_rotation_is_refused(cell: Cell) -> None:
    _wobble(cell, 2.5)  # ±2.5°: 5° between the farthest orientations
    ok, doc = cell.command("pivot", timeout_s=30.0)
    assert not ok and doc["error"] == "too_little_rotation", doc
    assert "at least 20 deg" in doc["message"]
    assert cell.calibration()["tool"] is None


def test_the_tool_is_cleared_by_a_put_and_a_get_only_reads_it(cell: Cell, tmp_path: Path) -> None:
    _wobble(cell, 25.0)
    ok, doc = cell.command("pivot", timeout_s=30.0)
    assert ok, doc
    key = cell.keys().cmd("tool")
    answers = list(cell.session.get(key, payload=b'{"clear": true}', timeout=10.0))
    assert len(answers) == 1 and answers[0].err is not None
    assert json.loads(answers[0].err.payload.to_bytes())["error"] == "bad_request"
    assert cell.calibration()["tool"] is not None  # the get changed nothing

    code, cleared, err = cell.cli("tool", "--clear")
    assert code == 0, err
    assert cleared["command"] == "tool" and cleared["cleared"] is True and cleared["tool"] is None
    assert cell.calibration()["tool"] is None
    assert json.loads(next(tmp_path.rglob("vive1.json")).read_text())["tool"] is None
    code, shown, err = cell.cli("tool")
    assert code == 0 and shown["tool"] is None, err


def test_the_tool_survives_a_restart(tmp_path: Path) -> None:
    """The tool is in the file: a service started again on it serves the tip at once."""
    args = ["--avg-samples", str(AVG_N), "--pivot-samples", str(PIVOT_N)]
    kwargs: dict[str, Any] = {"noise_mm": 0.0, "noise_deg": 0.0, "tip_offset_m": TIP_M}
    with (
        ServiceProcess(tmp_path, args) as first,
        open_cell(first, first.endpoint, **kwargs) as cell,
    ):
        _wobble(cell, 30.0)
        ok, pivot = cell.command("pivot", timeout_s=30.0)
        assert ok, pivot
    with (
        ServiceProcess(tmp_path, args) as second,
        open_cell(second, second.endpoint, **kwargs) as cell,
    ):
        ok, tool = cell.command("tool")
        assert ok and tool["tool"]["tip_offset_m"] == pivot["tip_offset_m"], tool
        first_seq = cell.move(DIVOT_C, (0.7071067811865476, 0.0, 0.7071067811865476, 0.0))
        [pose] = cell.homed_after(1, first_seq)
        truth = cell.sim.truth
        divot_b = np.array(truth.p_bc) + np.array(truth.r_bc) @ DIVOT_C
        assert pose["frame"] == "raw"  # no homing: the tip in F_b
        assert float(np.linalg.norm(_vector(pose["position"]) - divot_b)) < 1e-6, pose
