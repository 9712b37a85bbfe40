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

import functools
import json
import math
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from support.deploy import SECURE_DIR, open_role, secure_router_overrides
from support.deploy import router as router_process
from support.processes import LoggedProcess
from support.ros2_peers import (
    PUBLISHED,
    TEACH,
    N,
    Peer,
    PoseFeed,
    assert_taught_frame,
    at_position,
    homed_views,
    ros_cell,
)
from support.service import CLI, ServiceProcess
from support.sessions import Collector, get_json, open_session

SERVICES = (
    "teach",
    "zero",
    "reset",
    "load",
    "cancel",
    "pivot",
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
LEASE_S = 10.0  # Zenoh's default transport lease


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


def test_pose_tf_and_tf_static_equal_the_homed_pose_and_the_taught_frame(
    tmp_path: Path, router: str, ros2_peer: Path
) -> None:
    args = ("--pose-topic", "/tracker_homing/vive1/pose", "--tf")
    with ros_cell(tmp_path, router, ros2_peer, *args) as cell:
        views = homed_views(cell)
        zid = cell.zid
        publishers = {
            t["entity"]["name"]: t["entity"]
            for t in service_tokens(cell.peer, zid, True)
            if t["entity"]["kind"] == "publisher"
        }
        for pose, _ in views:
            assert (
                pose["attachment"]["source_gid"] == publishers["/tracker_homing/vive1/pose"]["gid"]
            )
        seqs = [e["attachment"]["sequence_number"] for e in cell.peer.of("pose")]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # none lost, in order

        calibration = get_json(cell.session, "tracker/vive1/calibration")[0][1]
        taught = [e for e in cell.peer.of("tf") if e["static"]]
        assert taught, "no /tf_static"
        assert_taught_frame(taught[-1], calibration)

        # a ROS 2 node that joins now still gets the taught frame (transient local)
        late = Peer(ros2_peer, cell.router, "--tf", "--node-name", "late_joiner")
        try:
            event = late.wait(lambda e: e["event"] == "tf" and e["static"], 15.0, "/tf_static")
            assert_taught_frame(event, calibration)
        finally:
            late.close()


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
                there = functools.partial(at_position, position_c=position, r_bc=r_bc, p_bc=p_bc)
                homed.wait_for_match(there, 15.0, start=mark)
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
        assert "10 Trigger services" in line, line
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
