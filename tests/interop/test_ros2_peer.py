"""`serve --ros2` against an independent ROS 2 node: `ros2-peer` (Rust, natnet_zenoh's ROS 2 layer).

Everything goes through a real zenohd router, as on a ROS 2 machine running
``ros2 run rmw_zenoh_cpp rmw_zenohd``: the service (client mode, ``--ros2``), the simulator
and the test's own Zenoh session (the simulator's ``sim/goto``, the ``homed`` poses, status
and calibration) connect to it, and so does ``ros2-peer``, whose JSON events are what a ROS 2
node receives. Expected values come from the Zenoh side of the service (homed pose,
calibration) and from the published type hashes, never from the ROS 2 code under test.

Run by ``make test-interop`` (not ``make test``): it needs zenohd and ros2-peer, which
``tests/interop/zenohd.sh`` and ``tests/interop/build_rust.sh`` build once into the cache.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from support.deploy import SECURE_DIR, open_role, secure_router_overrides
from support.deploy import router as router_process
from support.processes import LoggedProcess
from support.service import CLI, ServiceProcess
from support.sessions import Collector, Received, get_json, open_session
from support.zenohd import Zenohd

HERE = Path(__file__).resolve().parent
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
SERVICES = (
    "teach",
    "zero",
    "reset",
    "load",
    "cancel",
    "fit",
    "verify_p1",
    "verify_p2",
    "verify_p3",
)
PUBLISHERS = {  # topic: (DDS type, QoS text)
    "/tracker_homing/vive1/pose": ("geometry_msgs::msg::dds_::PoseStamped_", "::,10:,:,:,,"),
    "/tf": ("tf2_msgs::msg::dds_::TFMessage_", "::,10:,:,:,,"),
    "/tf_static": ("tf2_msgs::msg::dds_::TFMessage_", ":1:,1:,:,:,,"),
    "/diagnostics": ("diagnostic_msgs::msg::dds_::DiagnosticArray_", "::,10:,:,:,,"),
}
TEACH = ((0.0, 0.0, 0.0), (0.3, 0.0, 0.0), (0.1, 0.25, 0.0))  # P1, P2, P3 in F_c [m]
N = 20  # samples per window
LEASE_S = 10.0  # Zenoh's default transport lease


@pytest.fixture(scope="module")
def ros2_peer() -> Path:
    """``ros2-peer``, built by ``tests/interop/build_rust.sh`` (once, into the cache)."""
    done = subprocess.run(
        ["bash", str(HERE / "build_rust.sh")], capture_output=True, text=True, timeout=3600,
        check=False,
    )  # fmt: skip
    if done.returncode != 0:
        pytest.fail(f"build_rust.sh failed:\n{done.stderr[-3000:]}")
    lines = done.stdout.strip().splitlines()
    return Path(next(line.split("=", 1)[1] for line in lines if line.startswith("ros2_peer=")))


@pytest.fixture
def router(zenohd_dir: Path) -> Iterator[str]:
    """A zenohd with its default configuration on a free loopback port (no scouting), as
    ``rmw_zenohd`` is on a ROS machine."""
    with Zenohd(zenohd_dir, config=None) as zenohd:
        yield zenohd.endpoint


class Peer:
    """A running ``ros2-peer``: its JSON events (stdout, read by a thread), its commands."""

    def __init__(
        self, binary: Path, router: str, *args: str, env: dict[str, str] | None = None
    ) -> None:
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
                    raise AssertionError(f"ros2-peer: no {what} in {timeout_s:g} s")
                self._cond.wait(min(left, 0.2))

    def of(self, kind: str, start: int = 0) -> list[dict[str, Any]]:
        with self._cond:
            return [e for e in self.events[start:] if e["event"] == kind]

    def call(self, service: str, timeout_s: float = 20.0) -> dict[str, Any]:
        """``call SERVICE``: the response or call_error event."""
        start = self.mark()
        assert self.proc.stdin is not None
        self.proc.stdin.write(f"call {service} {timeout_s:g}\n")
        self.proc.stdin.flush()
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
    """Router, service (``--ros2``), simulator, the test's session and ``ros2-peer``."""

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


def service_tokens(peer: Peer, zid: str, alive: bool, start: int = 0) -> list[dict[str, Any]]:
    return [
        e
        for e in peer.of("token", start) + peer.of("token_unparsed", start)
        if e["alive"] is alive and f"/{zid}/" in e["key"]
    ]


def test_every_token_parses_as_an_rmw_zenoh_entity_and_goes_with_the_service(
    tmp_path: Path, router: str, ros2_peer: Path
) -> None:
    with ros_cell(tmp_path, router, ros2_peer) as cell:
        zid = cell.zid
        expected = 1 + len(PUBLISHERS) + len(SERVICES)
        deadline = time.monotonic() + 10.0
        while len(service_tokens(cell.peer, zid, True)) < expected:
            assert time.monotonic() < deadline, service_tokens(cell.peer, zid, True)
            time.sleep(0.05)
        tokens = service_tokens(cell.peer, zid, True)
        assert [t for t in tokens if t["event"] != "token"] == []  # every one parses
        entities = [t["entity"] for t in tokens]
        for entity in entities:
            assert (entity["domain"], entity["zid"], entity["node_id"]) == (0, zid, 0)
            assert (entity["enclave"], entity["namespace"]) == ("/", "/")
            assert entity["node_name"] == "tracker_homing"
        (node,) = [e for e in entities if e["kind"] == "node"]
        assert node["entity_id"] == 0
        publishers = {e["name"]: e for e in entities if e["kind"] == "publisher"}
        assert set(publishers) == set(PUBLISHERS)
        for name, (type_name, qos) in PUBLISHERS.items():
            entity = publishers[name]
            assert (entity["type_name"], entity["type_hash"], entity["qos"]) == (
                type_name,
                PUBLISHED[type_name],
                qos,
            )
        static = publishers["/tf_static"]["qos_parsed"]
        assert (static["reliability"], static["durability"], static["depth"]) == (
            "reliable",
            "transient_local",
            1,
        )
        services = {e["name"]: e for e in entities if e["kind"] == "service"}
        assert set(services) == {f"/tracker_homing/vive1/{s}" for s in SERVICES}
        for entity in services.values():
            trigger = "std_srvs::srv::dds_::Trigger_"
            assert (entity["type_name"], entity["type_hash"]) == (trigger, PUBLISHED[trigger])
        ids = sorted(e["entity_id"] for e in entities)
        assert ids == list(range(expected))  # unique within the node

        mark = cell.peer.mark()
        stopped_at = time.monotonic()
        assert cell.service.stop() == 0
        while len(service_tokens(cell.peer, zid, False, mark)) < expected:
            assert time.monotonic() - stopped_at < LEASE_S, "tokens outlived the lease"
            time.sleep(0.05)
        gone = {t["key"] for t in service_tokens(cell.peer, zid, False, mark)}
        assert gone == {t["key"] for t in tokens}


def _stamp(event: dict[str, Any]) -> tuple[int, int]:
    return event["stamp"]["sec"], event["stamp"]["nanosec"]


def _ros_stamp(stamp: float) -> tuple[int, int]:
    """The nearest (sec, nanosec) of a float stamp [s], in exact decimal arithmetic."""
    ns = (Decimal(stamp) * 1_000_000_000).to_integral_value(ROUND_HALF_EVEN)
    return int(ns // 1_000_000_000), int(ns % 1_000_000_000)


def _near(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Within 1 ns (the service rounds the float fraction, not the exact decimal)."""
    return abs((a[0] - b[0]) * 1_000_000_000 + a[1] - b[1]) <= 1


def test_pose_tf_and_tf_static_equal_the_homed_pose_and_the_taught_frame(
    tmp_path: Path, router: str, ros2_peer: Path
) -> None:
    args = ("--pose-topic", "/tracker_homing/vive1/pose", "--tf")
    with ros_cell(tmp_path, router, ros2_peer, *args) as cell:
        raw = cell.peer.wait(lambda e: e["event"] == "pose", 15.0, "a raw pose")
        assert raw["frame_id"] == "tracker_base"
        cell.teach_over_zenoh()
        seq = cell.goto((0.2, 0.1, 0.05))
        start = cell.homed.count
        cell.homed.wait_for(start + 100, 15.0)
        homed = [r.json() for r in cell.homed.items()[start:]]
        assert all(d["seq"] > seq and d["home_done"] for d in homed)
        last = _ros_stamp(homed[-1]["stamp"])

        def is_last(event: dict[str, Any]) -> bool:
            tf = event["event"] == "tf" and not event["static"]
            return tf and _near(_stamp(event["transforms"][0]), last)

        cell.peer.wait(is_last, 10.0, "the last homed pose on /tf")
        cell.peer.wait(
            lambda e: e["event"] == "pose" and _near(_stamp(e), last), 10.0, "the last pose"
        )
        poses = {_stamp(e): e for e in cell.peer.of("pose")}
        transforms = {
            _stamp(t): t for e in cell.peer.of("tf") if not e["static"] for t in e["transforms"]
        }
        zid = cell.zid
        publishers = {
            t["entity"]["name"]: t["entity"]
            for t in service_tokens(cell.peer, zid, True)
            if t["entity"]["kind"] == "publisher"
        }
        for doc in homed:
            want = _ros_stamp(doc["stamp"])
            (stamp,) = [s for s in poses if _near(s, want)]  # one pose per sample, stamp as sent
            pose, transform = poses[stamp], transforms[stamp]
            assert pose["frame_id"] == "cell"
            assert (transform["parent"], transform["child"]) == ("cell", "vive1")
            for xyz in ("x", "y", "z"):
                assert abs(pose["position"][xyz] - doc["position"][xyz]) <= 1e-9
                assert abs(transform["translation"][xyz] - doc["position"][xyz]) <= 1e-9
            for got in (pose["orientation"], transform["rotation"]):
                q = Rotation.from_quat([got[k] for k in "xyzw"])
                expected = Rotation.from_quat([doc["orientation"][k] for k in "xyzw"])
                assert (q * expected.inv()).magnitude() <= 1e-9
            assert (
                pose["attachment"]["source_gid"] == publishers["/tracker_homing/vive1/pose"]["gid"]
            )
        seqs = [e["attachment"]["sequence_number"] for e in cell.peer.of("pose")]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # none lost, in order

        calibration = get_json(cell.session, "tracker/vive1/calibration")[0][1]
        taught = [e for e in cell.peer.of("tf") if e["static"]]
        assert taught, "no /tf_static"
        _assert_taught_frame(taught[-1], calibration)

        # a ROS 2 node that joins now still gets the taught frame (transient local)
        late = Peer(ros2_peer, cell.router, "--tf", "--node-name", "late_joiner")
        try:
            event = late.wait(lambda e: e["event"] == "tf" and e["static"], 15.0, "/tf_static")
            _assert_taught_frame(event, calibration)
        finally:
            late.close()


def _assert_taught_frame(event: dict[str, Any], calibration: dict[str, Any]) -> None:
    (transform,) = event["transforms"]
    assert (transform["parent"], transform["child"]) == ("tracker_base", "cell")
    homing = calibration["homing"]
    for xyz in "xyz":
        assert abs(transform["translation"][xyz] - homing["p1"]["position"][xyz]) <= 1e-9
    rotation = Rotation.from_quat([transform["rotation"][k] for k in "xyzw"])
    taught = Rotation.from_matrix(np.array(homing["r_bc"]))
    assert (rotation * taught.inv()).magnitude() <= 1e-9


def test_trigger_calls_home_the_tracker_refuse_with_the_sentence_and_cancel(
    tmp_path: Path, router: str, ros2_peer: Path
) -> None:
    args = ("--pose-topic", "/tracker_homing/vive1/pose")
    with ros_cell(tmp_path, router, ros2_peer, *args) as cell:
        teach = "/tracker_homing/vive1/teach"
        for point, position in enumerate(TEACH, 1):
            cell.goto(position)
            response = cell.peer.call(teach)
            assert response["event"] == "response", response
            assert response["success"] is True and f"P{point} stored" in response["message"]
        assert "homing done" in response["message"]
        ok, status = get_json(cell.session, "tracker/vive1/status")[0]
        assert ok and status["home_done"] is True
        mark = cell.peer.mark()
        after = cell.peer.wait(lambda e: e["event"] == "pose", 10.0, "a homed pose", mark)
        assert after["frame_id"] == "cell"
        seq = cell.goto((0.1, 0.2, 0.3))
        homed = cell.homed.wait_for_match(lambda r: r.json()["seq"] > seq, 10.0).json()
        assert homed["home_done"] is True
        assert math.dist([homed["position"][k] for k in "xyz"], (0.1, 0.2, 0.3)) < 0.01

        # a refused point: P2 where P1 was taught (closer than min_point_distance_m)
        assert cell.peer.call(teach)["success"] is True  # P1 of a new homing
        refused = cell.peer.call(teach)
        ok, status = get_json(cell.session, "tracker/vive1/status")[0]
        assert refused["success"] is False
        assert refused["message"] == status["last_error"]["message"]
        assert status["last_error"]["error"] == "too_close"

        # cancel: a teach that cannot end (the simulator stopped), cancelled by a call
        cell.sim.proc.send_signal(signal.SIGSTOP)
        try:
            cell.peer.proc.stdin.write(f"call {teach} 30\n")  # type: ignore[union-attr]
            cell.peer.proc.stdin.flush()  # type: ignore[union-attr]
            deadline = time.monotonic() + 10.0
            while get_json(cell.session, "tracker/vive1/status")[0][1]["pending"] is None:
                assert time.monotonic() < deadline, "the teach did not start"
                time.sleep(0.05)
            cancel = cell.peer.call("/tracker_homing/vive1/cancel")
            assert cancel["success"] is True, cancel
            ended = cell.peer.wait(
                lambda e: e["event"] == "response" and e["service"] == teach
                and "cancel" in e["message"],
                10.0,
                "the cancelled teach's answer",
            )  # fmt: skip
            assert ended["success"] is False
        finally:
            cell.sim.proc.send_signal(signal.SIGCONT)


class PoseFeed:
    """``ros2-peer --publish-pose TOPIC`` as a mocap driver: a thread that publishes the body's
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
        assert self.peer.proc.stdin is not None
        while not self._stop.wait(0.01):
            with self._lock:
                p_b = self.p_bc + self.r_bc.apply(self._position_c)
                now = time.time_ns()
                stamp = (now // 10**9, now % 10**9)
                self.stamps.append(stamp)
                numbers = [*p_b, *q]
            line = " ".join(repr(float(v)) for v in numbers) + f" {stamp[0]} {stamp[1]}"
            try:
                self.peer.proc.stdin.write(f"pose {line}\n")
                self.peer.proc.stdin.flush()
            except (OSError, ValueError):  # the peer has quit
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def test_a_pose_stamped_from_a_ros2_node_feeds_and_homes_the_tracker(
    tmp_path: Path, router: str, ros2_peer: Path
) -> None:
    topic = "/mocap/rigid_body_1/pose"
    serve = ["--mode", "client", "--connect", router, "--ros2", "--avg-samples", str(N)]
    serve += ["--ros2-input", f"{topic}=vive1"]
    r_bc = Rotation.from_euler("zyx", [-64.0, 9.0, 21.0], degrees=True)
    p_bc = np.array([-0.7, 1.1, 2.3])
    with (
        ServiceProcess(tmp_path, serve, listen=False) as service,
        open_session("client", connect=[router]) as session,
        Collector(session, "tracker/vive1/homed", capacity=10_000) as homed,
    ):
        service.wait_for_log(f"ROS 2: {topic} (geometry_msgs/msg/PoseStamped) feeds vive1")
        peer = Peer(ros2_peer, router, "--publish-pose", topic)
        feed = PoseFeed(peer, r_bc, p_bc)
        try:
            [publisher] = peer.ready["publishers"]
            assert publisher["topic"] == topic
            for position in TEACH:
                feed.move_to(position)
                mark = homed.mark()  # a pose at the new place has reached the service
                at_position = functools.partial(_at, position_c=position, r_bc=r_bc, p_bc=p_bc)
                homed.wait_for_match(at_position, 15.0, start=mark)
                response = peer.call("/tracker_homing/vive1/teach")
                assert response["success"] is True, response
            assert "homing done" in response["message"]
            ok, calibration = get_json(session, "tracker/vive1/calibration")[0]
            assert ok and np.allclose(calibration["homing"]["r_bc"], r_bc.as_matrix(), atol=1e-9)
            feed.move_to((0.2, -0.1, 0.05))
            pose = homed.wait_for_match(
                lambda r: r.json()["frame"] == "homed"
                and math.dist([r.json()["position"][k] for k in "xyz"], (0.2, -0.1, 0.05)) < 1e-6,
                15.0,
            ).json()  # fmt: skip
            assert math.dist([pose["position"][k] for k in "xyz"], (0.2, -0.1, 0.05)) <= 1e-9
            sec, nanosec = feed.stamps[pose["seq"] - 1]  # seq: the publisher's sequence number
            assert pose["stamp"] == pytest.approx(sec + nanosec * 1e-9, abs=1e-6)
            subscription = [
                e["entity"]
                for e in peer.of("token")
                if e.get("entity", {}).get("kind") == "subscription"
                and e["entity"].get("name") == topic
            ]
            assert subscription and subscription[0]["node_name"] == "tracker_homing"
        finally:
            feed.stop()
            peer.close()


def _at(received: Received, position_c: Any, r_bc: Rotation, p_bc: np.ndarray) -> bool:
    """A raw (or homed) pose at ``position_c``: compared in F_b while raw."""
    doc = received.json()
    p = np.array([doc["position"][k] for k in "xyz"])
    expected = p_bc + r_bc.apply(position_c) if doc["frame"] == "raw" else np.array(position_c)
    return bool(np.linalg.norm(p - expected) < 1e-6)


# --- ROS 2 behind the secure router: the roles apply -----------------------------------------


@pytest.fixture
def secure_router() -> Iterator[str]:
    """A router running the committed secure config (deploy/zenoh/secure/router.json5, only
    the listener and the dictionary's path moved): zenoh 1.10.2's router and access control,
    as in zenohd, in a zenoh-python session (``tests/support/router_main.py``)."""
    with router_process(SECURE_DIR / "router.json5", secure_router_overrides()) as proc:
        yield proc.endpoint


def credentials(role: str) -> dict[str, str]:
    """``ZENOH_CONFIG_OVERRIDE`` with the user and password of ``role``, as a ROS 2 node under
    rmw_zenoh_cpp takes them."""
    user = f"transport/auth/usrpwd/user={json.dumps(role)}"
    password = f'transport/auth/usrpwd/password="EXAMPLE-ONLY-{role}-pw"'
    return {"ZENOH_CONFIG_OVERRIDE": f"{user};{password}"}


def test_through_the_secure_acl_an_operator_calls_a_trigger_and_a_viewer_cannot(
    tmp_path: Path, secure_router: str, ros2_peer: Path
) -> None:
    router = secure_router
    secure = ["--connect", router, "--zenoh-config"]
    serve = [*secure, str(SECURE_DIR / "service.json5"), "--ros2", "--avg-samples", str(N)]
    sim_cmd = [*CLI, "sim", *secure, str(SECURE_DIR / "feed.json5"), "--rate", "200"]
    pose = ("--pose-topic", "/tracker_homing/vive1/pose")
    reset = "/tracker_homing/vive1/reset"
    with (
        ServiceProcess(tmp_path, serve, listen=False) as service,
        open_role("viewer", router) as viewer_session,
    ):
        line = service.wait_for_log("ROS 2 node /tracker_homing")
        assert "9 Trigger services" in line, line
        sim = LoggedProcess(sim_cmd)
        peers: list[Peer] = []
        try:
            sim.wait_for_log("sim: tracker vive1 publishing")
            operator = Peer(ros2_peer, router, *pose, env=credentials("operator"))
            peers.append(operator)
            viewer = Peer(ros2_peer, router, *pose, env=credentials("viewer"))
            peers.append(viewer)
            for peer in peers:  # both read the topics
                peer.wait(lambda e: e["event"] == "pose", 15.0, "a pose through the ACL")
            # the viewer's call is dropped by the router: it never reaches the service
            refused = viewer.call(reset, 5.0)
            assert refused["event"] == "call_error", refused
            [(ok, status)] = get_json(viewer_session, "tracker/vive1/status")
            assert ok and status["last_result"] is None, status
            # the operator's call runs
            answer = operator.call(reset)
            assert answer["event"] == "response" and answer["success"] is True, answer
            [(ok, status)] = get_json(viewer_session, "tracker/vive1/status")
            assert ok and status["last_result"]["command"] == "reset", status
        finally:
            for peer in peers:
                peer.close()
            sim.stop()
