"""`tracker-homing feed openvr` against a stand-in for the SteamVR runtime, over real Zenoh.

The stand-in answers the three IVRSystem calls the feeder makes and fills openvr's own
``TrackedDevicePose_t`` array, as SteamVR does. Each device state carries its own position,
so a sample that should not have been sent (a disconnected device, an invalid pose, a tracking
result other than Running_OK) shows by its position. Expected poses: scipy's reading of the
float32 matrix, turned by Rx(+90°). Nothing here ran against SteamVR; on this machine the real
runtime is absent, which gives the exit-3 case.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import openvr
import pytest
from scipy.spatial.transform import Rotation

from support.cli import CliProcess, assert_clean_error
from support.sessions import Collector, SessionFactory, free_port, tcp_endpoint
from tracker_homing.cli.feed import run_feed_openvr
from tracker_homing.cli.parser import build_parser
from tracker_homing.contract.exit_codes import ExitCode

R_UP = Rotation.from_euler("x", 90.0, degrees=True)
TOL = 1e-9
RATE_HZ = 200.0


@dataclass(frozen=True)
class DeviceState:
    """One device slot of the stand-in: what SteamVR would report for it."""

    kind: int
    serial: str
    position: tuple[float, float, float]
    rotation: Rotation
    connected: bool = True
    valid: bool = True
    result: int = openvr.TrackingResult_Running_OK


class StandInSteamVR:
    """The IVRSystem calls of the feeder, answered from ``devices`` (index → state)."""

    def __init__(self, devices: dict[int, DeviceState]) -> None:
        self._lock = threading.Lock()
        self.devices = dict(devices)
        self.polls = 0

    def set(self, index: int, state: DeviceState) -> None:
        with self._lock:
            self.devices[index] = state

    def getTrackedDeviceClass(self, index: int) -> int:
        with self._lock:
            state = self.devices.get(index)
        return openvr.TrackedDeviceClass_Invalid if state is None else state.kind

    def getStringTrackedDeviceProperty(self, index: int, prop: int) -> str:
        assert prop == openvr.Prop_SerialNumber_String
        with self._lock:
            return self.devices[index].serial

    def getDeviceToAbsoluteTrackingPose(self, origin: int, predicted_s: float, poses: Any) -> Any:
        assert origin == openvr.TrackingUniverseStanding
        assert predicted_s == 0.0
        with self._lock:
            self.polls += 1
            for index in range(len(poses)):
                pose = poses[index]
                state = self.devices.get(index)
                if state is None:
                    pose.bDeviceIsConnected = pose.bPoseIsValid = 0
                    pose.eTrackingResult = openvr.TrackingResult_Uninitialized
                    continue
                block = np.hstack([state.rotation.as_matrix(), np.reshape(state.position, (3, 1))])
                for i in range(3):
                    for j in range(4):
                        pose.mDeviceToAbsoluteTracking.m[i][j] = float(block[i, j])
                pose.bDeviceIsConnected = int(state.connected)
                pose.bPoseIsValid = int(state.valid)
                pose.eTrackingResult = state.result
        return poses


def _f32(v: tuple[float, ...]) -> np.ndarray:
    return np.asarray(v, dtype=np.float32).astype(np.float64)


def _expected(state: DeviceState) -> tuple[np.ndarray, Rotation]:
    """The Z-up pose of the float32 numbers SteamVR would hold for ``state``."""
    m = state.rotation.as_matrix().astype(np.float32).astype(np.float64)
    return R_UP.apply(_f32(state.position)), R_UP * Rotation.from_matrix(m)


def _matches(doc: dict[str, Any], state: DeviceState) -> bool:
    p, r = _expected(state)
    got_p = np.array([doc["position"][k] for k in "xyz"])
    q = doc["orientation"]
    got_r = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]])
    return bool(np.max(np.abs(got_p - p)) < TOL and (got_r.inv() * r).magnitude() < TOL)


def _state(serial: str, at: tuple[float, float, float], seed: int, **kw: Any) -> DeviceState:
    return DeviceState(
        openvr.TrackedDeviceClass_GenericTracker,
        serial,
        at,
        Rotation.random(random_state=seed),
        **kw,
    )


@pytest.fixture
def endpoint(zsession: SessionFactory) -> Iterator[tuple[str, Any]]:
    """A listening peer session on a free port: (its endpoint, the session)."""
    where = tcp_endpoint(free_port())
    yield where, zsession("peer", listen=[where])


def _args(*argv: str) -> Any:
    return build_parser().parse_args(["feed", "openvr", *argv])


def test_loop_sends_only_valid_connected_tracked_devices(endpoint: tuple[str, Any]) -> None:
    """Valid devices send their pose (= scipy to 1e-9) at the rate asked for; a disconnected
    device, an invalid pose and an out-of-range result send nothing; a device switched on
    later is found by its serial; the unmapped HMD never appears."""
    where, session = endpoint
    a1 = _state("LHR-A", (0.1, 1.0, -0.2), 1)
    a3 = _state("LHR-A", (0.4, 1.1, 0.3), 3)
    b_invalid = _state("LHR-B", (9.0, 9.0, 9.0), 4, valid=False)
    b_ok = _state("LHR-B", (-0.5, 0.8, 0.6), 5)
    b_out = _state("LHR-B", (7.0, 7.0, 7.0), 6, result=openvr.TrackingResult_Running_OutOfRange)
    c_late = _state("LHR-C", (1.5, 0.2, -1.0), 7)
    hmd = replace(_state("LHR-HMD", (0.0, 1.7, 0.0), 8), kind=openvr.TrackedDeviceClass_HMD)
    steamvr = StandInSteamVR({0: hmd, 1: a1, 2: b_invalid})
    raw = {t: Collector(session, f"tracker/{t}/raw") for t in ("vive1", "ref1", "vive2")}
    everything = Collector(session, "tracker/**")
    args = _args(
        *("--device", "LHR-A=vive1", "--device", "LHR-B=ref1", "--device", "LHR-C=vive2"),
        *("--connect", where, "--rate", str(RATE_HZ), "--duration", "60"),
    )
    stop = threading.Event()
    codes: list[int] = []
    feeder = threading.Thread(
        target=lambda: codes.append(
            run_feed_openvr(args, stop, runtime=lambda: contextlib.nullcontext(steamvr))
        )
    )
    feeder.start()
    try:
        raw["vive1"].wait_for_match(lambda r: _matches(r.json(), a1), timeout_s=20.0)
        raw["vive1"].wait_for(10, timeout_s=10.0)
        steamvr.set(1, replace(a1, connected=False))
        steamvr.set(2, b_ok)
        steamvr.set(3, c_late)
        raw["ref1"].wait_for_match(lambda r: _matches(r.json(), b_ok), timeout_s=10.0)
        raw["vive2"].wait_for(10, timeout_s=10.0)
        polls_before = steamvr.polls
        raw["ref1"].wait_for(raw["ref1"].count + 10, timeout_s=10.0)
        steamvr.set(2, b_out)
        steamvr.set(1, a3)
        start = raw["vive1"].count
        raw["vive1"].wait_for_match(lambda r: _matches(r.json(), a3), start=start, timeout_s=10.0)
        raw["vive1"].wait_for(raw["vive1"].count + 10, timeout_s=10.0)
        polls_after = steamvr.polls
    finally:
        stop.set()
        feeder.join(5.0)
    assert not feeder.is_alive()
    assert codes == [ExitCode.OK]
    assert polls_after > polls_before
    vive1, ref1, vive2 = (raw[t].values() for t in ("vive1", "ref1", "vive2"))
    assert all(_matches(d, a1) or _matches(d, a3) for d in vive1)  # nothing while disconnected
    assert any(_matches(d, a1) for d in vive1) and any(_matches(d, a3) for d in vive1)
    assert all(_matches(d, b_ok) for d in ref1)  # nothing while invalid or out of range
    assert all(_matches(d, c_late) for d in vive2)
    for docs in (vive1, ref1, vive2):
        assert [d["seq"] for d in docs] == list(range(1, len(docs) + 1))
        stamps = [d["stamp"] for d in docs]
        assert stamps == sorted(stamps) and 1.7e9 < stamps[0] < 1e10
    keys = {item.key for item in everything.items()}
    assert keys == {"tracker/vive1/raw", "tracker/ref1/raw", "tracker/vive2/raw"}


def test_loop_keeps_the_rate(endpoint: tuple[str, Any]) -> None:
    """Over --duration 1 at 200 Hz: no more polls than the rate allows, and most of them."""
    where, _ = endpoint
    steamvr = StandInSteamVR({1: _state("LHR-A", (0.0, 1.0, 0.0), 1)})
    args = _args("--device", "LHR-A=vive1", "--connect", where, "--rate", "200", "--duration", "1")
    code = run_feed_openvr(args, threading.Event(), runtime=lambda: contextlib.nullcontext(steamvr))
    assert code == ExitCode.OK
    assert 100 <= steamvr.polls <= 202


def test_list_prints_what_steamvr_sees(capsys: pytest.CaptureFixture[str]) -> None:
    steamvr = StandInSteamVR(
        {
            0: replace(_state("LHR-HMD", (0, 0, 0), 1), kind=openvr.TrackedDeviceClass_HMD),
            3: _state("LHR-A", (0, 0, 0), 2),
        }
    )
    code = run_feed_openvr(
        _args("--list"), threading.Event(), runtime=lambda: contextlib.nullcontext(steamvr)
    )
    assert code == ExitCode.OK
    lines = [line.split() for line in capsys.readouterr().out.splitlines()]
    assert lines == [["0", "HMD", "LHR-HMD"], ["3", "GenericTracker", "LHR-A"]]


def test_without_steamvr_or_the_extra_one_line_errors() -> None:
    """This machine has no SteamVR: exit 3, one line; no openvr package: exit 2, one line;
    no --device: exit 2."""
    code, _, stderr = CliProcess("feed", "openvr", "--list").finish(timeout_s=30.0)
    assert code == 3, stderr
    assert_clean_error(stderr)
    assert "cannot reach SteamVR" in stderr
    code, _, stderr = CliProcess("feed", "openvr").finish(timeout_s=30.0)
    assert code == 2, stderr
    assert_clean_error(stderr)
    for module, extra, argv in (
        ("openvr", "openvr", "['feed', 'openvr', '--list']"),
        ("motioncapture", "mocap", "['feed', 'mocap', '--system', 'mock', '--body', 'a=vive1']"),
    ):
        hidden = (
            f"import sys; sys.modules[{module!r}] = None; "
            f"from tracker_homing.cli.main import main; main({argv})"
        )
        done = subprocess.run(
            [sys.executable, "-c", hidden], capture_output=True, text=True, timeout=30
        )
        assert done.returncode == 2, done.stderr
        assert_clean_error(done.stderr)
        assert f"pip install 'tracker-homing[{extra}]'" in done.stderr
