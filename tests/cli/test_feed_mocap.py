"""`tracker-homing feed mocap` through libmotioncapture's own `mock` backend and a real service.

The mock serves static rigid bodies from a string, at a fixed rate; each teach point is one
run of the feeder with the body where the point is. The body poses are made from a known frame
F_c in a Y-up source (R_mc, o_m below); the expected taught frame in the Z-up F_b is derived
here with scipy: R_bc = Rx(+90°)·R_mc, P1_b = Rx(+90°)·o_m. The mock holds float32 numbers, so
the tolerances are a few float32 steps of a metre.

libmotioncapture's mock cannot take a body away while it runs (its bodies are fixed at
connect). A body that disappears is therefore shown by handing over from a feeder whose frames
hold the body to one whose frames (still arriving, with another body in them) do not.
"""

from __future__ import annotations

import shlex
import signal
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from support.cli import STOP_WITHIN_S, CliProcess, assert_clean_error
from support.recipes import ShellRecipe, find_blocks
from support.service import TEACH_POINTS, TEACH_ROTATIONS, ServiceProcess
from support.sessions import Collector, SessionFactory, get_json, get_json_when_ready

R_UP = Rotation.from_euler("x", 90.0, degrees=True)
R_MC = Rotation.from_euler("zyx", [30.0, -10.0, 5.0], degrees=True)  # F_c's axes, source frame
O_M = np.array([0.4, 1.1, -0.3])  # P1, F_c's origin, in the source frame [m]
PROBE_C = (0.3, 0.25, 0.1)  # a point of F_c, after homing [m]
PROBE_ROTATION = Rotation.from_euler("zyx", [-20.0, 15.0, 40.0], degrees=True)
POSITION_TOL_M = 2e-6
ANGLE_TOL_RAD = 5e-6


def _rotation(wxyz: Sequence[float]) -> Rotation:
    w, x, y, z = wxyz
    return Rotation.from_quat([x, y, z, w])


def _doc_rotation(doc: dict[str, float]) -> Rotation:
    return Rotation.from_quat([doc["x"], doc["y"], doc["z"], doc["w"]])


def _vector(doc: dict[str, float]) -> np.ndarray:
    return np.array([doc["x"], doc["y"], doc["z"]])


def _mock_body(name: str, p_c: Sequence[float], r_c: Rotation) -> str:
    """libmotioncapture's mock body ``name(x,y,z,qw,qx,qy,qz)`` of a pose in F_c."""
    p = O_M + R_MC.apply(p_c)
    x, y, z, w = (R_MC * r_c).as_quat()
    numbers = ",".join(f"{v:.9f}" for v in (*p, w, x, y, z))
    return f"{name}({numbers})"


@pytest.fixture
def service(tmp_path: Path) -> Iterator[ServiceProcess]:
    """The service for vive1 and ref1: windows of 20 samples, lost after 0.5 s."""
    args = ["--tracker", "vive1", "--tracker", "ref1", "--avg-samples", "20"]
    with ServiceProcess(tmp_path, [*args, "--loss-timeout-s", "0.5"]) as served:
        yield served


def _feeder(service: ServiceProcess, bodies: Sequence[str], *maps: str) -> CliProcess:
    """``feed mocap --system mock --up y`` with the mock's bodies, mapped by ``maps``."""
    args = ["feed", "mocap", "--system", "mock", "--up", "y", "--connect", service.endpoint]
    for body_map in maps:
        args += ["--body", body_map]
    args += ["--option", "rigid_bodies=" + ";".join(bodies), "--option", "frequency=200"]
    feeder = CliProcess(*args)
    feeder.wait_stderr("feeding mock")
    return feeder


def _stop(feeder: CliProcess) -> str:
    """SIGINT: exit 0 within a second; its stderr."""
    code, took = feeder.signal_and_time(signal.SIGINT)
    assert code == 0, feeder.stderr_tail()
    assert took < STOP_WITHIN_S, f"{took:.2f} s"
    return feeder.stderr_tail()


def _status(session: zenoh.Session, tracker: str) -> dict[str, Any]:
    [(ok, doc)] = get_json_when_ready(session, f"tracker/{tracker}/status")
    assert ok, doc
    assert isinstance(doc, dict)
    return doc


def _homed_from(collector: Collector, start: int, count: int = 5) -> list[dict[str, Any]]:
    collector.wait_for(start + count, timeout_s=20.0)
    return [item.json() for item in collector.items()[start : start + count]]


def test_mock_feed_homes_the_known_frame_and_a_missing_body_is_lost(
    service: ServiceProcess, zsession: SessionFactory
) -> None:
    """Three feeder runs teach P1, P2, P3 placed by a known frame; the frame taught is that
    frame and a fourth pose comes out homed where F_c says; then frames without the body
    make vive1 lost while ref1, in the same frames, stays tracked."""
    session = zsession("client", connect=[service.endpoint])
    homed = Collector(session, "tracker/vive1/homed")
    for point, (p_c, q_c) in enumerate(zip(TEACH_POINTS, TEACH_ROTATIONS, strict=True), 1):
        start = homed.count
        feeder = _feeder(service, [_mock_body("tool", p_c, _rotation(q_c))], "tool=vive1")
        _homed_from(homed, start)  # the service has samples of this pose
        [(ok, reply)] = get_json(session, "tracker/vive1/cmd/teach", timeout_s=15.0)
        assert ok, reply
        assert reply["point"] == point
        assert reply["spread_mm"] < 1e-3  # a static body
        assert "samples sent: vive1" in _stop(feeder)

    [(ok, calibration)] = get_json(session, "tracker/vive1/calibration")
    assert ok, calibration
    homing = calibration["homing"]
    r_bc = Rotation.from_matrix(np.array(homing["r_bc"]))
    assert (r_bc.inv() * (R_UP * R_MC)).magnitude() < ANGLE_TOL_RAD
    p1_b = _vector(homing["p1"]["position"])
    assert np.max(np.abs(p1_b - R_UP.apply(O_M))) < POSITION_TOL_M

    start = homed.count
    holder = _feeder(service, [_mock_body("tool", PROBE_C, PROBE_ROTATION)], "tool=vive1")
    for pose in _homed_from(homed, start):
        assert pose["frame"] == "homed"
        assert np.max(np.abs(_vector(pose["position"]) - PROBE_C)) < POSITION_TOL_M
        assert (_doc_rotation(pose["orientation"]).inv() * PROBE_ROTATION).magnitude() < (
            ANGLE_TOL_RAD
        )
    assert _status(session, "vive1")["tracking"] == "ok"

    # frames keep coming (with ref1's body "other" in them) but hold no "tool"
    lost_before = _status(session, "vive1")["lost_count"]
    ref1 = Collector(session, "tracker/ref1/homed")
    other = _feeder(service, ["other(1,2,3,1,0,0,0)"], "tool=vive1", "other=ref1")
    ref1.wait_for(1, timeout_s=20.0)  # its frames reach the service (a loaded start lags)
    _stop(holder)
    statuses = Collector(session, "tracker/vive1/status")
    statuses.wait_for_match(lambda r: r.json()["tracking"] == "lost", timeout_s=10.0)
    assert _status(session, "vive1")["lost_count"] == lost_before + 1
    assert _status(session, "ref1")["tracking"] == "ok"
    summary = _stop(other)
    assert "samples sent: vive1 0, ref1 " in summary, summary
    assert "samples sent: vive1 0, ref1 0" not in summary, summary


def test_readme_mock_recipe_sends_the_stated_pose(
    service: ServiceProcess, zsession: SessionFactory
) -> None:
    """The documented mock recipe (Real trackers), as printed: its body at (0.1, 1.2, -0.4) in
    a Y-up system arrives Z up at (0.1, 0.4, 1.2), turned Rx(+90°), accepted by the service."""
    [block] = [b for b in find_blocks("Real trackers") if b.recipe]
    command = ShellRecipe.parse(block.text).find("feed mocap --system mock")
    argv = shlex.split(command.replace("\\\n", " "))
    assert argv[0] == "$th"
    session = zsession("client", connect=[service.endpoint])
    raw = Collector(session, "tracker/vive1/raw")
    feeder = CliProcess(*argv[1:], "--connect", service.endpoint)
    code, _, stderr = feeder.finish(timeout_s=30.0)
    assert code == 0, stderr
    docs = raw.values()
    assert docs, stderr
    assert [d["seq"] for d in docs] == list(range(1, len(docs) + 1))
    for doc in docs:
        assert np.max(np.abs(_vector(doc["position"]) - (0.1, 0.4, 1.2))) < POSITION_TOL_M
        assert (_doc_rotation(doc["orientation"]).inv() * R_UP).magnitude() < ANGLE_TOL_RAD
    status = _status(session, "vive1")
    assert status["samples"]["accepted"] >= len(docs) and status["samples"]["rejected"] == 0


def _clean_error(stderr: str) -> None:
    """One error line after the progress line ``connecting to …``, no traceback."""
    assert_clean_error("\n".join(x for x in stderr.splitlines() if "connecting to" not in x))


def test_mock_feed_errors_are_one_line(service: ServiceProcess) -> None:
    """A system this wheel lacks (NOKOV) and a bad --body: exit 2; no server: exit 3."""
    base = ["feed", "mocap", "--connect", service.endpoint, "--body", "tool=vive1"]
    nokov = CliProcess(*base, "--system", "nokov", "--host", "127.0.0.1")
    code, _, stderr = nokov.finish(timeout_s=30.0)
    assert code == 2, stderr
    _clean_error(stderr)
    assert "without nokov" in stderr
    bad = CliProcess(*base, "--system", "mock", "--body", "x=bad id")
    code, _, stderr = bad.finish(timeout_s=30.0)
    assert code == 2, stderr
    _clean_error(stderr)
    unreadable = CliProcess(*base, "--system", "mock", "--option", "frequency=abc")
    code, _, stderr = unreadable.finish(timeout_s=30.0)
    assert code == 2, stderr
    _clean_error(stderr)
    assert "could not read a setting of mock (ValueError: stoi)" in stderr
    # Vicon's connect waits for a server forever: --timeout gives up, SIGINT stops it at once
    vicon = CliProcess(*base, "--system", "vicon", "--host", "127.0.0.1", "--timeout", "1.5")
    code, _, stderr = vicon.finish(timeout_s=30.0)
    assert code == 3, stderr
    _clean_error(stderr)
    assert "no connection to vicon at 127.0.0.1 within 1.5 s" in stderr
    waiting = CliProcess(*base, "--system", "vicon", "--host", "127.0.0.1", "--timeout", "60")
    waiting.wait_stderr("connecting to vicon at 127.0.0.1")
    _stop(waiting)
