"""`make demo`: the service on its embedded default homing a simulated tracker, end to end.

Starts `tracker-homing serve` (peer mode, tcp/127.0.0.1:7447, no router) as a
child process, a simulated tracker with a hidden base frame, teaches P1, P2, P3
through the service's Zenoh interface, then prints the homed pose of a few known
positions next to the ground truth. Exits 0 and leaves nothing running.
"""

from __future__ import annotations

import contextlib
import math
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import orjson
import zenoh

from ..core.rotations import (
    Quat,
    Vec3,
    matrix_to_quat,
    quat_conjugate,
    quat_multiply,
    zyx_deg_to_matrix,
)
from ..io.settings import DEFAULT_ENDPOINT
from ..io.zenoh_config import client_config
from .simulator import SimulatedTracker

TRACKER = "vive1"


def _quat_deg(gamma: float, beta: float, alpha: float) -> Quat:
    return matrix_to_quat(zyx_deg_to_matrix(gamma, beta, alpha))


def _angle_deg(a: Quat, b: Quat) -> float:
    w = abs(quat_multiply(quat_conjugate(a), b)[0])
    return math.degrees(2.0 * math.acos(min(1.0, w)))


@contextlib.contextmanager
def _service(folder: Path) -> Iterator[subprocess.Popen[str]]:
    cmd = [
        sys.executable,
        "-m",
        "tracker_homing.cli",
        "serve",
        "--tracker",
        TRACKER,
        "--calibration-path",
        str(folder / "{id}.json"),
    ]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ready = threading.Event()

    def relay_log() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            sys.stderr.write(f"  service | {line}")
            if " under " in line:  # "serving vive1 under tracker/"
                ready.set()
        ready.set()

    threading.Thread(target=relay_log, daemon=True).start()
    try:
        if not ready.wait(30.0) or proc.poll() is not None:
            raise SystemExit(f"the service did not start (is {DEFAULT_ENDPOINT} already in use?)")
        yield proc
    finally:
        proc.terminate()
        try:
            code = proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        print(f"service stopped (exit code {code})")


def _command(session: zenoh.Session, name: str, timeout_s: float = 15.0) -> dict[str, Any]:
    for reply in session.get(f"tracker/{TRACKER}/cmd/{name}", timeout=timeout_s):
        if reply.ok is not None:
            doc: dict[str, Any] = orjson.loads(reply.ok.payload.to_bytes())
            return doc
        raise SystemExit(f"{name} failed: {reply.err.payload.to_string()}")
    raise SystemExit(f"no reply to {name}")


def _wait_for_service(session: zenoh.Session, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(f"tracker/{TRACKER}/status", timeout=1.0):
            if reply.ok is not None:
                return
        time.sleep(0.1)
    raise SystemExit("the service does not answer status")


def _pose_after(poses: queue.Queue[dict[str, Any]], seq: int, timeout_s: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        doc = poses.get(timeout=max(0.01, deadline - time.monotonic()))
        if doc["seq"] >= seq:
            return doc


def main() -> int:
    """Runs the demo; returns the exit code."""
    print("tracker-homing demo: service (peer, tcp/127.0.0.1:7447) + simulated tracker\n")
    with (
        tempfile.TemporaryDirectory(prefix="tracker-homing-demo-") as folder,
        _service(Path(folder)),
        zenoh.open(client_config([DEFAULT_ENDPOINT], 10.0)) as session,
    ):
        _wait_for_service(session)
        poses: queue.Queue[dict[str, Any]] = queue.Queue(maxsize=10_000)

        def on_pose(sample: zenoh.Sample) -> None:
            with contextlib.suppress(queue.Full):
                poses.put_nowait(orjson.loads(sample.payload.to_bytes()))

        session.declare_subscriber(f"tracker/{TRACKER}/homed", on_pose)
        with SimulatedTracker(session, TRACKER, rate_hz=250.0, seed=7) as sim:
            print("simulator: 250 Hz, noise 0.3 mm / 0.05 deg, hidden base frame (seed 7)")
            print(f"reset: {_command(session, 'reset')['message']}")
            teach_points: list[tuple[str, Vec3, Quat]] = [
                ("P1 (origin)", (0.0, 0.0, 0.0), _quat_deg(30.0, 10.0, -5.0)),
                ("P2 (+X axis)", (0.6, 0.0, 0.0), _quat_deg(-40.0, 0.0, 20.0)),
                ("P3 (+Y side)", (0.25, 0.45, 0.0), _quat_deg(90.0, -15.0, 0.0)),
            ]
            for name, position, orientation in teach_points:
                sim.move_to(position, orientation)
                _pose_after(poses, sim.samples_sent)  # the service sees the new position
                reply = _command(session, "teach")
                print(
                    f"teach {name:13} at {position} m: {reply['message']} "
                    f"({reply['samples']} samples, spread {reply['spread_mm']:.2f} mm, "
                    f"{reply['spread_deg']:.3f} deg)"
                )
            quality = reply["quality"]
            print(
                f"frame quality: |P1P2| {quality['p1_p2_m']:.3f} m, |P1P3| "
                f"{quality['p1_p3_m']:.3f} m, angle {quality['angle_deg']:.1f} deg\n"
            )
            print("  truth in F_c [mm]            homed pose [mm]                 error")
            probes: list[tuple[Vec3, Quat]] = [
                ((0.1, 0.2, 0.05), _quat_deg(0.0, 0.0, 0.0)),
                ((0.4, -0.1, 0.3), _quat_deg(45.0, 20.0, -30.0)),
                ((-0.2, 0.3, 0.1), _quat_deg(-120.0, 60.0, 170.0)),
            ]
            worst_mm = worst_deg = 0.0
            for position, orientation in probes:
                sim.move_to(position, orientation)
                doc = _pose_after(poses, sim.samples_sent)
                p = doc["position"]
                got = (p["x"], p["y"], p["z"])
                o = doc["orientation"]
                err_mm = 1000.0 * math.dist(got, position)
                err_deg = _angle_deg((o["w"], o["x"], o["y"], o["z"]), orientation)
                worst_mm, worst_deg = max(worst_mm, err_mm), max(worst_deg, err_deg)
                truth_mm = " ".join(f"{1000 * v:7.1f}" for v in position)
                homed_mm = " ".join(f"{1000 * v:7.1f}" for v in got)
                print(f"  {truth_mm}      {homed_mm}      {err_mm:.2f} mm {err_deg:.3f} deg")
            sim.move_to(*probes[1])
            _pose_after(poses, sim.samples_sent)
            zero = _command(session, "zero")
            doc = _pose_after(poses, sim.samples_sent)
            p = doc["position"]
            print(
                f"\nzero at the second probe: {zero['message']}; now reads "
                f"({1000 * p['x']:.2f}, {1000 * p['y']:.2f}, {1000 * p['z']:.2f}) mm, "
                f"zyx {[round(a, 2) for a in doc['zyx_deg']]} deg"
            )
            print(
                f"\nworst error over the probes: {worst_mm:.2f} mm, {worst_deg:.3f} deg "
                "(single samples with 0.3 mm / 0.05 deg noise)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
