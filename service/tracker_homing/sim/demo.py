"""`make demo`: the service homing a simulated tracker, end to end, on a port of its own.

Starts `tracker-homing serve` (peer mode, listening on a free port of 127.0.0.1 or on
``--port``, make's ``DEMO_PORT``; no router)
as a child process, waits until it has announced that it serves and is still alive, then,
through the service's Zenoh interface only and only on that port, teaches P1, P2, P3 of a
simulated tracker with a hidden base frame and prints the homed pose of a few known
positions next to the ground truth. It never commands a service it did not start: whatever
else runs on the machine (a service or router on 7447, say) is never reached. Exits 0 and
leaves nothing running; a service that does not start, or dies, fails it with one line.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import zenoh

from ..contract.exit_codes import CommandFailed
from ..contract.keys import DEFAULT_TRACKER
from ..contract.payloads import HomedPose, TeachHomedReply
from ..contract.reading import read_json
from ..core.rotations import Quat, Vec3, quat_angle_deg, zyx_deg_to_quat
from ..io.client import Reply, TrackerClient, client_config, open_session
from ..io.settings import ENV_PREFIX
from .simulator import SimulatedTracker

M = TypeVar("M")

TRACKER = DEFAULT_TRACKER
READY = " under "  # the service's "serving vive1 under tracker/": every queryable declared
START_TIMEOUT_S = 30.0


class DemoFailed(Exception):
    """The demo cannot go on; the message says why in one line."""


def free_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


@contextlib.contextmanager
def demo_service(folder: Path, endpoint: str) -> Iterator[subprocess.Popen[str]]:
    """`serve` on ``endpoint``, yielded once it announced readiness and is alive."""
    cmd = [
        *(sys.executable, "-m", "tracker_homing.cli", "serve"),
        *("--tracker", TRACKER, "--listen", endpoint),
        *("--calibration-path", str(folder / "{id}.json")),
    ]
    # Its settings are these options alone: a TRACKER_HOMING_CONNECT exported for the client
    # commands would connect the demo's service to another one, and the demo would command both.
    env = {name: value for name, value in os.environ.items() if not name.startswith(ENV_PREFIX)}
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    state = threading.Condition()
    seen: dict[str, Any] = {"ready": False, "ended": False, "last": ""}

    def relay_log() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            sys.stderr.write(f"  service | {line}")
            with state:
                seen["last"] = line.strip()
                seen["ready"] = seen["ready"] or READY in line
                state.notify_all()
        with state:
            seen["ended"] = True
            state.notify_all()

    threading.Thread(target=relay_log, daemon=True).start()
    try:
        with state:
            state.wait_for(lambda: seen["ready"] or seen["ended"], START_TIMEOUT_S)
            ready, last = seen["ready"], seen["last"]
        if not ready or proc.poll() is not None:
            reason = last or f"no ready line within {START_TIMEOUT_S:g} s"
            raise DemoFailed(f"the service on {endpoint} did not start: {reason}")
        yield proc
    finally:
        proc.terminate()
        try:
            code = proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        print(f"service stopped (exit code {code})")


def _ok(reply: Reply[M], what: str) -> M:
    if not reply.ok:
        raise DemoFailed(f"{what} failed: {reply.message}")
    return reply.value


def _wait_for_service(client: TrackerClient, timeout_s: float = 10.0) -> None:
    """Until the service answers ``status`` (its queryables take a moment to be known)."""
    deadline = time.monotonic() + timeout_s
    while True:
        with contextlib.suppress(CommandFailed):
            _ok(client.status(timeout_s=1.0), "status")
            return
        if time.monotonic() >= deadline:
            raise DemoFailed("the service does not answer status")
        time.sleep(0.1)


def _pose_after(poses: queue.Queue[HomedPose], seq: int, timeout_s: float = 5.0) -> HomedPose:
    """The first homed pose of a sample from ``seq`` on."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            doc = poses.get(timeout=max(0.01, deadline - time.monotonic()))
        except queue.Empty:
            raise DemoFailed(f"no homed pose from seq {seq} within {timeout_s:g} s") from None
        if doc.seq >= seq:
            return doc


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"tracker-homing demo: {message.removeprefix('argument ')}\n")


def _port(text: str) -> int:
    if not text.isdecimal() or not 1 <= int(text) <= 65535:
        raise argparse.ArgumentTypeError(f"must be a TCP port 1 … 65535 (got {text!r})")
    return int(text)


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the demo; returns the exit code (0; 1 with one line on stderr; 2 for a bad
    ``--port``)."""
    parser = _Parser(
        prog="tracker-homing demo", description="The service homing a simulated tracker."
    )
    parser.add_argument(
        "--port", type=_port, help="the service's port on 127.0.0.1 (default: a free one)"
    )
    port = parser.parse_args(argv).port
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    print(f"tracker-homing demo: service (peer, {endpoint}) + simulated tracker\n")
    try:
        with (
            tempfile.TemporaryDirectory(prefix="tracker-homing-demo-") as folder,
            demo_service(Path(folder), endpoint),
            open_session(client_config([endpoint], 10.0), timeout_s=10.0, where=endpoint) as s,
        ):
            _run(s, TrackerClient(s, TRACKER))
    except (DemoFailed, CommandFailed) as exc:
        print(f"demo failed: {exc}", file=sys.stderr)
        return 1
    return 0


def _run(session: zenoh.Session, client: TrackerClient) -> None:
    _wait_for_service(client)
    poses: queue.Queue[HomedPose] = queue.Queue(maxsize=10_000)

    def on_pose(sample: zenoh.Sample) -> None:
        with contextlib.suppress(queue.Full):
            poses.put_nowait(read_json(HomedPose, sample.payload.to_bytes(), "a homed pose"))

    session.declare_subscriber(client.keys.homed, on_pose)
    with SimulatedTracker(session, TRACKER, rate_hz=250.0, seed=7) as sim:
        print("simulator: 250 Hz, noise 0.3 mm / 0.05 deg, hidden base frame (seed 7)")
        print(f"reset: {_ok(client.command('reset'), 'reset').message}")
        teach_points: list[tuple[str, Vec3, Quat]] = [
            ("P1 (origin)", (0.0, 0.0, 0.0), zyx_deg_to_quat(30.0, 10.0, -5.0)),
            ("P2 (+X axis)", (0.6, 0.0, 0.0), zyx_deg_to_quat(-40.0, 0.0, 20.0)),
            ("P3 (+Y side)", (0.25, 0.45, 0.0), zyx_deg_to_quat(90.0, -15.0, 0.0)),
        ]
        for name, position, orientation in teach_points:
            sim.move_to(position, orientation)
            _pose_after(poses, sim.samples_sent)  # the service sees the new position
            reply = _ok(client.teach(), f"teach {name}")
            print(
                f"teach {name:13} at {position} m: {reply.message} "
                f"({reply.samples} samples, spread {reply.spread_mm:.2f} mm, "
                f"{reply.spread_deg:.3f} deg)"
            )
        if not isinstance(reply, TeachHomedReply):
            raise DemoFailed(f"P3 did not complete the homing: {reply.message}")
        quality = reply.quality
        print(
            f"frame quality: |P1P2| {quality.p1_p2_m:.3f} m, |P1P3| "
            f"{quality.p1_p3_m:.3f} m, angle {quality.angle_deg:.1f} deg\n"
        )
        print("  truth in F_c [mm]            homed pose [mm]                 error")
        probes: list[tuple[Vec3, Quat]] = [
            ((0.1, 0.2, 0.05), zyx_deg_to_quat(0.0, 0.0, 0.0)),
            ((0.4, -0.1, 0.3), zyx_deg_to_quat(45.0, 20.0, -30.0)),
            ((-0.2, 0.3, 0.1), zyx_deg_to_quat(-120.0, 60.0, 170.0)),
        ]
        worst_mm = worst_deg = 0.0
        for position, orientation in probes:
            sim.move_to(position, orientation)
            pose = _pose_after(poses, sim.samples_sent)
            got = pose.position.as_tuple()
            err_mm = 1000.0 * math.dist(got, position)
            err_deg = quat_angle_deg(pose.orientation.wxyz(), orientation)
            worst_mm, worst_deg = max(worst_mm, err_mm), max(worst_deg, err_deg)
            truth_mm = " ".join(f"{1000 * v:7.1f}" for v in position)
            homed_mm = " ".join(f"{1000 * v:7.1f}" for v in got)
            print(f"  {truth_mm}      {homed_mm}      {err_mm:.2f} mm {err_deg:.3f} deg")
        sim.move_to(*probes[1])
        _pose_after(poses, sim.samples_sent)
        zero = _ok(client.zero(), "zero")
        pose = _pose_after(poses, sim.samples_sent)
        p = pose.position
        print(
            f"\nzero at the second probe: {zero.message}; now reads "
            f"({1000 * p.x:.2f}, {1000 * p.y:.2f}, {1000 * p.z:.2f}) mm, "
            f"zyx {[round(a, 2) for a in pose.zyx_deg]} deg"
        )
        print(
            f"\nworst error over the probes: {worst_mm:.2f} mm, {worst_deg:.3f} deg "
            "(single samples with 0.3 mm / 0.05 deg noise)"
        )


if __name__ == "__main__":
    sys.exit(main())
