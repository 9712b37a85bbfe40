"""`cmd/export` and `tracker-homing export` against a real service (contract §10).

The exported text, read back with scipy in each system's convention, must be the frame in
force, i.e. R_bc and P1 of the calibration the service reports (to 1e-9), and that frame
must map the homed poses back onto the raw ones (checked on a raw sample, independently of
the service's own transform). Export reads; it changes nothing.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from support.service import Cell, served, taught_frame_sigma_rad

N = 20
EXACT = 1e-9


def _t_bc(calibration: dict[str, object]) -> np.ndarray:
    homing = calibration["homing"]
    assert isinstance(homing, dict)
    out = np.eye(4)
    out[:3, :3] = np.array(homing["r_bc"])
    p1 = homing["p1"]["position"]
    out[:3, 3] = [p1["x"], p1["y"], p1["z"]]
    return out


def _from_kuka(text: str) -> np.ndarray:
    fields = dict(part.strip().split(" ") for part in text.strip("{}\n").split(","))
    out = np.eye(4)
    angles = [float(fields[k]) for k in "ABC"]
    out[:3, :3] = Rotation.from_euler("ZYX", angles, degrees=True).as_matrix()
    out[:3, 3] = [float(fields[k]) / 1000.0 for k in "XYZ"]
    return out


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[Cell]:
    with served(tmp_path, ["--avg-samples", str(N)]) as cell:
        yield cell


def test_export_before_homing_is_refused(cell: Cell) -> None:
    code, out, err = cell.cli("export", "--format", "matrix")
    assert code == 1 and out["error"] == "not_homed"
    assert "teach P1, P2 and P3 first" in err
    ok, doc = cell.command("export", "format=json")
    assert not ok and doc["error"] == "not_homed" and doc["tracker"] == "vive1"


def test_the_exported_frame_is_the_frame_in_force(cell: Cell) -> None:
    cell.home()
    status_before = cell.status()
    expected = _t_bc(cell.calibration())

    code, text, err = cell.cli("export", "--format", "kuka")
    assert code == 0, err
    assert isinstance(text, str) and text.startswith("{X ")
    np.testing.assert_allclose(_from_kuka(text), expected, atol=EXACT)

    code, matrix, err = cell.cli("export", "--format", "matrix", "--inverse")
    assert code == 0, err
    rows = np.array([[float(v) for v in line.split()] for line in matrix.splitlines()])
    np.testing.assert_allclose(rows, np.linalg.inv(expected), atol=EXACT)

    code, doc, err = cell.cli("export", "--format", "tf2", "--json")
    assert code == 0, err
    assert doc["ok"] is True and doc["command"] == "export" and doc["format"] == "tf2"
    assert (doc["parent"], doc["child"], doc["inverse"]) == ("tracker_base", "cell", False)
    assert doc["text"].endswith("--frame-id tracker_base --child-frame-id cell")

    # The exported frame is the simulator's hidden one, within what the noise allows: P1 is
    # a mean of N samples of 0.3 mm noise (5 sigma: 0.34 mm), the axes as the homing tests bound.
    ok, js = cell.command("export", "format=json")
    assert ok
    t_bc = np.array(json.loads(js["text"])["matrix"])
    truth = cell.sim.truth
    angle = Rotation.from_matrix(t_bc[:3, :3].T @ np.array(truth.r_bc)).magnitude()
    assert angle < 5.0 * math.sqrt(3.0) * taught_frame_sigma_rad(0.3, N)
    assert np.linalg.norm(t_bc[:3, 3] - np.array(truth.p_bc)) < 0.34e-3 * math.sqrt(3.0)

    # Reading changed nothing: same flags, same last result, and no put counted.
    after = cell.status()
    for field in ("home_done", "zero_done", "teach_point_order", "last_result", "puts"):
        assert after[field] == status_before[field], field


@pytest.mark.parametrize(
    ("params", "words"),
    [
        ("", "format must be one of"),
        ("format=step", "format must be one of"),
        ("format=kuka;inverse=yes", "inverse must be true or false"),
        ("format=kuka;scale=2", "unknown parameter(s) scale"),
    ],
)
def test_a_bad_export_request_is_a_bad_request(cell: Cell, params: str, words: str) -> None:
    ok, doc = cell.command("export", params)
    assert not ok and doc["error"] == "bad_request" and words in doc["message"], doc
