"""A frame fitted to N points, and the calibration history, against a real service (§10).

The simulator's hidden frame is the truth: points taught with ``teach?at`` at known F_c
positions must give it back (within the noise), the fit's residuals must be what scipy's
rigid fit of the file's own points gives, a point taught 10 mm off is the outlier, and
``fit?drop=N`` leaves it out. Every save adds one history revision; ``load?revision=N``
restores revision N's frame exactly, as a new revision.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from support.service import Cell, served

N = 20
#: Known points of the cell [m, F_c] (the simulator's F_c is the truth frame).
POINTS_C = [(0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.2, 0.4, 0.0), (0.5, 0.4, 0.1), (0.0, 0.4, 0.2)]


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[Cell]:
    with served(tmp_path, ["--avg-samples", str(N)]) as cell:
        yield cell


def teach_points(cell: Cell, taught_c: list[tuple[float, float, float]], at_c: list[Any]) -> None:
    """Moves to each ``taught_c`` and teaches it as the known position ``at_c``."""
    for k, (where, at) in enumerate(zip(taught_c, at_c, strict=True), start=1):
        doc = cell.teach_at(where, params="at=" + ",".join(repr(v) for v in at))
        assert doc["fit_point"] == k and doc["fit_points"] == k, doc
        assert doc["at_c"] == dict(zip("xyz", at, strict=True))


def scipy_residuals_mm(homing: dict[str, Any]) -> np.ndarray:
    """The residuals of scipy's rigid fit of the file's points [mm]."""
    at_c = np.array([[p["at_c"][k] for k in "xyz"] for p in homing["points"]])
    measured = np.array([[p["window"]["position"][k] for k in "xyz"] for p in homing["points"]])
    centre_c, centre_b = at_c.mean(axis=0), measured.mean(axis=0)
    rotation, _ = Rotation.align_vectors(measured - centre_b, at_c - centre_c)
    r = rotation.as_matrix()
    residuals: np.ndarray = (
        np.linalg.norm(at_c @ r.T + (centre_b - r @ centre_c) - measured, axis=1) * 1000.0
    )
    return residuals


def test_fit_gives_the_hidden_frame_and_scipys_residuals(cell: Cell, tmp_path: Path) -> None:
    ok, doc = cell.command("fit")
    assert not ok and doc["error"] == "too_few_points", doc
    teach_points(cell, POINTS_C, POINTS_C)
    code, reply, err = cell.cli("fit")
    assert code == 0, err
    assert reply["command"] == "fit" and reply["points"] == 5 and reply["outliers"] == []
    assert reply["home_done"] is True and reply["uncertainty"] is not None

    saved = json.loads((tmp_path / "vive1.json").read_text())
    homing = saved["homing"]
    assert homing["method"] == "fitted" and len(homing["points"]) == 5
    np.testing.assert_allclose(reply["residuals_mm"], scipy_residuals_mm(homing), atol=1e-9)

    truth = cell.sim.truth  # 0.3 mm noise, 20 samples: the frame within about a millimetre
    angle = Rotation.from_matrix(np.array(homing["r_bc"]).T @ np.array(truth.r_bc)).magnitude()
    assert np.degrees(angle) < 0.2
    origin = np.array([homing["origin"][k] for k in "xyz"])
    assert np.linalg.norm(origin - np.array(truth.p_bc)) < 1e-3

    # The homed pose at a known point reads that point.
    first = cell.move((0.3, 0.1, 0.05))
    pose = cell.homed_after(1, first)[0]
    measured = np.array([pose["position"][k] for k in "xyz"])
    assert np.linalg.norm(measured - np.array([0.3, 0.1, 0.05])) < 2e-3
    assert pose["frame"] == "homed"


def test_a_point_taught_10_mm_off_is_the_outlier_and_drop_refits(cell: Cell) -> None:
    wrong = [list(p) for p in POINTS_C]
    wrong[3][1] += 0.010  # the person typed the wrong Y for point 4
    teach_points(cell, POINTS_C, wrong)
    ok, fitted = cell.command("fit")
    assert ok, fitted
    assert fitted["outliers"] == [4] and fitted["worst_point"] == 4

    code, refit, err = cell.cli("fit", "--drop", "4")
    assert code == 0, err
    assert refit["dropped"] == 4 and refit["points"] == 4 and refit["outliers"] == []
    assert refit["rms_mm"] < fitted["rms_mm"]
    # The drop is kept: another fit has four points.
    ok, again = cell.command("fit")
    assert ok and again["points"] == 4 and again["dropped"] is None
    ok, bad = cell.command("fit", "drop=9")
    assert not ok and bad["error"] == "bad_request"


def test_history_lists_every_save_and_load_revision_rolls_back(cell: Cell) -> None:
    code, empty, err = cell.cli("history")
    assert code == 0 and empty["entries"] == [], err
    cell.home()  # revision 1: three-point
    three_point = cell.calibration()["homing"]
    teach_points(cell, POINTS_C, POINTS_C)
    ok, doc = cell.command("fit")  # revision 2: fitted
    assert ok, doc
    fitted = cell.calibration()["homing"]

    code, listed, err = cell.cli("history")
    assert code == 0, err
    entries = listed["entries"]
    assert [e["revision"] for e in entries] == [1, 2]
    assert [(e["kind"], e["method"]) for e in entries] == [
        ("teach", "three_point"),
        ("fit", "fitted"),
    ]
    assert entries[0]["change_mm"] is None
    p1 = np.array([three_point["p1"]["position"][k] for k in "xyz"])
    origin = np.array([fitted["origin"][k] for k in "xyz"])
    assert entries[1]["change_mm"] == pytest.approx(np.linalg.norm(origin - p1) * 1000.0)
    relative = np.array(three_point["r_bc"]).T @ np.array(fitted["r_bc"])
    expected_deg = np.degrees(Rotation.from_matrix(relative).magnitude())
    assert entries[1]["change_deg"] == pytest.approx(expected_deg, abs=1e-9)

    code, restored, err = cell.cli("load", "--revision", "1")
    assert code == 0, err
    assert restored["revision"] == 1 and restored["home_done"] is True
    assert cell.calibration()["homing"] == three_point  # exactly the older frame
    ok, listed = cell.command("history")
    assert ok
    assert [(e["revision"], e["kind"]) for e in listed["entries"]][-1] == (3, "load")
    assert listed["entries"][-1]["change_deg"] == pytest.approx(expected_deg, abs=1e-9)

    ok, missing = cell.command("load", "revision=7")
    assert not ok and missing["error"] == "no_revision", missing
    assert cell.calibration()["homing"] == three_point
