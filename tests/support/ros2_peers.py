"""The ROS 2 peers of the interop tests (``ros2-peer``, ``hiroz-peer``) and the cell around them.

Both peers speak the JSON line protocol of ``tests/interop/README.md``: events on stdout, one
per line, commands on stdin. :class:`Peer` runs one; :func:`ros_cell` starts a service with
``--ros2`` and the simulator on a router, then the peer; :class:`PoseFeed` makes a peer publish
a rigid body's ``PoseStamped`` as a mocap driver does. Expected values come from the Zenoh side
of the service and from the published type hashes, never from the ROS 2 code under test.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

from .processes import LoggedProcess
from .service import CLI, ServiceProcess
from .sessions import Collector, Received, get_json, open_session

PUBLISHED = {  # RIHS01 hashes published for ROS 2 Jazzy (and Kilted)
    "geometry_msgs::msg::dds_::PoseStamped_": (
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    ),
    "tf2_msgs::msg::dds_::TFMessage_": (
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
    ),
    "diagnostic_msgs::msg::dds_::DiagnosticArray_": (
        "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e"
    ),
    "std_srvs::srv::dds_::Trigger_": (
        "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f"
    ),
}
TEACH = ((0.0, 0.0, 0.0), (0.3, 0.0, 0.0), (0.1, 0.25, 0.0))  # P1, P2, P3 in F_c [m]
N = 20  # samples per window


class Peer:
    """A running peer (``ros2-peer`` or ``hiroz-peer``): its JSON events (stdout, read by a
    thread), its commands."""

    def __init__(
        self, binary: Path, router: str, *args: str, env: dict[str, str] | None = None
    ) -> None:
        self.name = binary.name
        self.events: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self.proc = subprocess.Popen(
            [str(binary), "--connect", router, *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "RUST_LOG": "warn", **(env or {})},
        )
        threading.Thread(target=self._read, daemon=True).start()
        self.ready = self.wait(lambda e: e["event"] == "ready", 30.0, "ready")

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            event = json.loads(line)
            with self._cond:
                self.events.append(event)
                self._cond.notify_all()

    def mark(self) -> int:
        with self._cond:
            return len(self.events)

    def wait(
        self,
        predicate: Callable[[dict[str, Any]], bool],
        timeout_s: float,
        what: str,
        start: int = 0,
    ) -> dict[str, Any]:
        """The first event from index ``start`` that ``predicate`` accepts."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for event in self.events[start:]:
                    if predicate(event):
                        return event
                start = len(self.events)
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise AssertionError(f"{self.name}: no {what} in {timeout_s:g} s")
                self._cond.wait(min(left, 0.2))

    def of(self, kind: str, start: int = 0) -> list[dict[str, Any]]:
        with self._cond:
            return [e for e in self.events[start:] if e["event"] == kind]

    def send(self, line: str) -> None:
        """Writes one command line."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(f"{line}\n")
        self.proc.stdin.flush()

    def call(self, service: str, timeout_s: float = 20.0, verb: str = "call") -> dict[str, Any]:
        """``call SERVICE`` (or ``verb SERVICE``): the response or call_error event."""
        start = self.mark()
        self.send(f"{verb} {service} {timeout_s:g}")
        return self.wait(
            lambda e: e["event"] in ("response", "call_error") and e["service"] == service,
            timeout_s + 10.0,
            f"answer of {service}",
            start,
        )

    def close(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            with contextlib.suppress(OSError):
                self.proc.stdin.write("quit\n")
                self.proc.stdin.close()
            try:
                self.proc.wait(15.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)


@dataclass
class RosCell:
    """Router, service (``--ros2``), simulator, the test's session and a peer."""

    router: str
    service: ServiceProcess
    session: zenoh.Session
    homed: Collector
    peer: Peer
    sim: LoggedProcess

    @property
    def zid(self) -> str:
        ok, status = get_json(self.session, "tracker/vive1/status")[0]
        assert ok, status
        return str(status["service"]["zid"])

    def goto(self, position: tuple[float, float, float]) -> int:
        """Moves the simulator (F_c, m); returns the seq of its first sample there."""
        payload = {"position": dict(zip("xyz", position, strict=True))}
        ((ok, reply),) = get_json(self.session, "tracker/vive1/sim/goto", payload)
        assert ok, reply
        seq: int = reply["seq"]
        self.homed.wait_for_match(lambda r: r.json()["seq"] > seq, 10.0, what="a moved sample")
        return seq

    def teach_over_zenoh(self) -> None:
        for point in TEACH:
            self.goto(point)
            ((ok, reply),) = get_json(self.session, "tracker/vive1/cmd/teach", timeout_s=15.0)
            assert ok, reply


@contextlib.contextmanager
def ros_cell(tmp_path: Path, router: str, peer_binary: Path, *peer_args: str) -> Iterator[RosCell]:
    serve = ["--mode", "client", "--connect", router, "--ros2", "--avg-samples", str(N)]
    sim_cmd = [*CLI, "sim", "--mode", "client", "--connect", router, "--rate", "200"]
    with (
        ServiceProcess(tmp_path, serve, listen=False) as service,
        open_session("client", connect=[router]) as session,
        Collector(session, "tracker/vive1/homed") as homed,
    ):
        service.wait_for_log("ROS 2 node /tracker_homing")
        sim = LoggedProcess(sim_cmd)
        peer = None
        try:
            sim.wait_for_log("sim: tracker vive1 publishing")
            homed.wait_for(1, 15.0)
            peer = Peer(peer_binary, router, *peer_args)
            yield RosCell(router, service, session, homed, peer, sim)
        finally:
            if peer is not None:
                peer.close()
            sim.stop()


def homed_views(cell: RosCell) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """Homes the tracker over Zenoh, moves it and collects 100 homed poses; returns the peer's
    ``(pose, transform)`` of each (matched by header stamp), asserted equal to the Zenoh pose
    within 1e-9 m / 1e-9 rad, with the frame ids as sent. The peer subscribes to the pose topic
    and ``/tf``; its first pose (before the homing) is raw, in ``tracker_base``."""
    raw = cell.peer.wait(lambda e: e["event"] == "pose", 15.0, "a raw pose")
    assert raw["frame_id"] == "tracker_base"
    cell.teach_over_zenoh()
    seq = cell.goto((0.2, 0.1, 0.05))
    start = cell.homed.count
    cell.homed.wait_for(start + 100, 15.0)
    homed = [r.json() for r in cell.homed.items()[start:]]
    assert all(d["seq"] > seq and d["home_done"] for d in homed)
    last = ros_stamp(homed[-1]["stamp"])

    def is_last(event: dict[str, Any]) -> bool:
        tf = event["event"] == "tf" and not event["static"]
        return tf and near_stamp(stamp_of(event["transforms"][0]), last)

    cell.peer.wait(is_last, 10.0, "the last homed pose on /tf")
    cell.peer.wait(
        lambda e: e["event"] == "pose" and near_stamp(stamp_of(e), last), 10.0, "the last pose"
    )
    poses = {stamp_of(e): e for e in cell.peer.of("pose")}
    transforms = {
        stamp_of(t): t for e in cell.peer.of("tf") if not e["static"] for t in e["transforms"]
    }
    views = []
    for doc in homed:
        want = ros_stamp(doc["stamp"])
        (stamp,) = [s for s in poses if near_stamp(s, want)]  # one pose per sample, stamp as sent
        pose, transform = poses[stamp], transforms[stamp]
        assert pose["frame_id"] == "cell"
        assert (transform["parent"], transform["child"]) == ("cell", "vive1")
        assert_pose_equal(pose["position"], pose["orientation"], doc)
        assert_pose_equal(transform["translation"], transform["rotation"], doc)
        views.append((pose, transform))
    return views


def stamp_of(event: dict[str, Any]) -> tuple[int, int]:
    """The ``(sec, nanosec)`` of a pose event or of one transform of a tf event."""
    return event["stamp"]["sec"], event["stamp"]["nanosec"]


def ros_stamp(stamp: float) -> tuple[int, int]:
    """The nearest (sec, nanosec) of a float stamp [s], in exact decimal arithmetic."""
    ns = (Decimal(stamp) * 1_000_000_000).to_integral_value(ROUND_HALF_EVEN)
    return int(ns // 1_000_000_000), int(ns % 1_000_000_000)


def near_stamp(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Within 1 ns (the service rounds the float fraction, not the exact decimal)."""
    return abs((a[0] - b[0]) * 1_000_000_000 + a[1] - b[1]) <= 1


def assert_pose_equal(got_position: dict[str, float], got_q: dict[str, float], doc: Any) -> None:
    """A ROS 2 position and quaternion equal a Zenoh ``homed`` pose within 1e-9 m / 1e-9 rad."""
    for xyz in "xyz":
        assert abs(got_position[xyz] - doc["position"][xyz]) <= 1e-9
    q = Rotation.from_quat([got_q[k] for k in "xyzw"])
    expected = Rotation.from_quat([doc["orientation"][k] for k in "xyzw"])
    assert (q * expected.inv()).magnitude() <= 1e-9


def assert_taught_frame(event: dict[str, Any], calibration: dict[str, Any]) -> None:
    """A ``/tf_static`` event is the taught frame: ``tracker_base`` → ``cell`` at P1, R_bc."""
    (transform,) = event["transforms"]
    assert (transform["parent"], transform["child"]) == ("tracker_base", "cell")
    homing = calibration["homing"]
    for xyz in "xyz":
        assert abs(transform["translation"][xyz] - homing["p1"]["position"][xyz]) <= 1e-9
    rotation = Rotation.from_quat([transform["rotation"][k] for k in "xyzw"])
    taught = Rotation.from_matrix(np.array(homing["r_bc"]))
    assert (rotation * taught.inv()).magnitude() <= 1e-9


class PoseFeed:
    """A peer's ``--publish-pose TOPIC`` as a mocap driver: a thread that publishes the body's
    pose in a hidden base frame at 100 Hz (``pose`` commands), each with its header stamp."""

    def __init__(self, peer: Peer, r_bc: Rotation, p_bc: np.ndarray) -> None:
        self.peer, self.r_bc, self.p_bc = peer, r_bc, p_bc
        self._position_c = np.zeros(3)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.stamps: list[tuple[int, int]] = []
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def move_to(self, position_c: tuple[float, float, float]) -> int:
        """Moves the body; returns how many poses were published before."""
        with self._lock:
            self._position_c = np.array(position_c)
            return len(self.stamps)

    def _run(self) -> None:
        q = self.r_bc.as_quat()  # x y z w
        while not self._stop.wait(0.01):
            with self._lock:
                p_b = self.p_bc + self.r_bc.apply(self._position_c)
                now = time.time_ns()
                stamp = (now // 10**9, now % 10**9)
                self.stamps.append(stamp)
                numbers = [*p_b, *q]
            line = " ".join(repr(float(v)) for v in numbers) + f" {stamp[0]} {stamp[1]}"
            try:
                self.peer.send(f"pose {line}")
            except (OSError, ValueError):  # the peer has quit
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def at_position(received: Received, position_c: Any, r_bc: Rotation, p_bc: np.ndarray) -> bool:
    """A raw (or homed) pose at ``position_c``: compared in F_b while raw."""
    doc = received.json()
    p = np.array([doc["position"][k] for k in "xyz"])
    expected = p_bc + r_bc.apply(position_c) if doc["frame"] == "raw" else np.array(position_c)
    return bool(np.linalg.norm(p - expected) < 1e-6)
