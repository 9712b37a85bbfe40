"""`serve --ros2 --ros2-input TOPIC=ID` through real Zenoh: a PoseStamped topic, published the
way an rmw_zenoh_cpp publisher does (the data key with its type hash, CDR, the attachment),
is the tracker's raw feed.

The publisher here lays its CDR out by hand (``pose_stamped_cdr``, not the code under test) in
a hidden base frame drawn with scipy; the taught frame and the homed poses are compared with
it. The same input through a Rust ROS 2 node is in ``tests/interop/test_ros2_peer.py``.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from support.ros2_cdr import pose_stamped_cdr
from support.service import TEACH_POINTS, ServiceProcess
from support.sessions import Collector, get_json, get_json_when_ready, open_session
from tracker_homing.wire import ros2_messages as ros

TOPIC = "/mocap/rigid_body_1/pose"
KEYS = "tracker/vive1"
RATE_HZ = 200.0
SERVE = ["--ros2", "--ros2-domain", "0", "--avg-samples", "20", "--ros2-input", f"{TOPIC}=vive1"]
R_BC = Rotation.from_euler("zyx", [37.0, -12.0, 8.0], degrees=True)
P_BC = np.array([1.2, -0.4, 0.9])


def data_key(topic: str, type_hash: str | None = None) -> str:
    key = ros.data_key(0, ros.Endpoint("MP", topic, ros.POSE_STAMPED, ros.Qos()))
    return key if type_hash is None else key.rsplit("/", 1)[0] + "/" + type_hash


class PoseStampedFeed:
    """A mocap driver's publisher: PoseStamped of one rigid body at RATE_HZ, in F_b."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._publisher = session.declare_publisher(key)
        self._gid = bytes(range(16))
        self._seq = itertools.count(1)
        self._lock = threading.Lock()
        self._pose_c = np.zeros(3)
        self.sent: dict[int, tuple[float, np.ndarray]] = {}  # seq -> (stamp, p_c)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def move_to(self, position_c: tuple[float, float, float]) -> int:
        """Moves the body; returns the first seq at the new place."""
        with self._lock:
            self._pose_c = np.array(position_c, dtype=float)
            return len(self.sent) + 1

    def _run(self) -> None:
        while not self._stop.wait(1.0 / RATE_HZ):
            with self._lock:
                p_c = self._pose_c.copy()
                seq = next(self._seq)
                stamp_ns = time.time_ns()
                self.sent[seq] = (stamp_ns / 1e9, p_c)
            p_b = P_BC + R_BC.apply(p_c)
            cdr = pose_stamped_cdr(
                tuple(p_b), tuple(R_BC.as_quat()), stamp_ns // 10**9, stamp_ns % 10**9
            )
            attachment = ros.encode_attachment(seq, stamp_ns, self._gid)
            self._publisher.put(cdr, attachment=attachment)

    def __enter__(self) -> PoseStampedFeed:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._publisher.undeclare()


@pytest.fixture
def service(tmp_path: Path) -> Iterator[tuple[ServiceProcess, zenoh.Session]]:
    with (
        ServiceProcess(tmp_path, SERVE) as svc,
        open_session("client", connect=[svc.endpoint]) as session,
    ):
        svc.wait_for_log(f"ROS 2: {TOPIC} (geometry_msgs/msg/PoseStamped) feeds vive1")
        yield svc, session


def _teach(session: zenoh.Session, homed: Collector, feed: PoseStampedFeed, at: Any) -> Any:
    first = feed.move_to(at)
    homed.wait_for_match(lambda r: r.json()["seq"] >= first, 15.0, start=0, what="the new pose")
    [(ok, reply)] = get_json(session, f"{KEYS}/cmd/teach", timeout_s=15.0)
    assert ok, reply
    return reply


def test_a_pose_stamped_topic_homes_the_tracker(
    service: tuple[ServiceProcess, zenoh.Session],
) -> None:
    _svc, session = service
    with (
        Collector(session, f"{KEYS}/homed", capacity=10_000) as homed,
        PoseStampedFeed(session, data_key(TOPIC)) as feed,
    ):
        for point in TEACH_POINTS:
            reply = _teach(session, homed, feed, point)
        assert reply["home_done"] is True
        [(ok, calibration)] = get_json(session, f"{KEYS}/calibration")
        assert ok
        assert np.allclose(calibration["homing"]["r_bc"], R_BC.as_matrix(), atol=1e-9)
        first = feed.move_to((0.25, 0.1, -0.05))
        pose = homed.wait_for_match(
            lambda r: r.json()["seq"] >= first and r.json()["frame"] == "homed", 15.0
        ).json()
    p = pose["position"]
    assert np.allclose([p["x"], p["y"], p["z"]], [0.25, 0.1, -0.05], atol=1e-9)
    stamp, _p_c = feed.sent[pose["seq"]]  # seq is the publisher's sequence number
    assert pose["stamp"] == pytest.approx(stamp, abs=1e-6)  # the header stamp


def test_malformed_cdr_is_counted_and_the_token_is_a_subscription(
    service: tuple[ServiceProcess, zenoh.Session],
) -> None:
    _svc, session = service
    humble = data_key(TOPIC, "TypeHashNotSupported")  # a Humble publisher's key
    good = pose_stamped_cdr((0.1, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0), 1765700000, 0)
    with Collector(session, f"{KEYS}/homed") as homed:
        session.put(humble, good)
        homed.wait_for(1)
        for bad in (b"", b"\x00\x01\x00\x00\x01", good[:-8]):
            session.put(data_key(TOPIC), bad)
        session.put(data_key(TOPIC), good)
        homed.wait_for(2)
    [(ok, status)] = get_json_when_ready(session, f"{KEYS}/status", timeout_s=10.0)
    assert ok and status["samples"]["rejected_by_reason"] == {"ros2_bad_cdr": 3}
    assert status["samples"]["accepted"] == 2
    tokens = [
        str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/**", timeout=2.0) if r.ok
    ]
    mangled = TOPIC.replace("/", "%")
    subscriptions = [t for t in tokens if f"/MS/%/%/tracker_homing/{mangled}/" in t]
    assert len(subscriptions) == 1, tokens
    assert "geometry_msgs::msg::dds_::PoseStamped_" in subscriptions[0]
