"""MAVLink in and out of the real service, over real UDP on 127.0.0.1 and real Zenoh.

The service, the bridge and the simulator CLI run as subprocesses; the test owns
every socket it receives on (bound to port 0) and learns the service's MAVLink
input port from its log line (``udpin:127.0.0.1:0`` binds any free port), so no
port is guessed. Datagrams on loopback from one socket to one socket arrive in
order and one thread decodes them, so a good frame sent last and seen on Zenoh
proves that every earlier datagram has been counted.

Noise bounds (simulator noise σ_p [m] per axis, σ_r [rad] per axis of the
rotation-vector noise, N samples averaged per taught point, K = 5 "sigmas"):

- frame angle error  θ_f ≤ K·√3·σ_p·√(2/N) / min(|P1P2|, d(P3, X axis))
  (each taught direction is the difference of two N-sample means);
- position error of one homed sample ≤ K·√3·σ_p·(1 + 1/√N) + θ_f·|p_c|;
- orientation error of one homed sample ≤ K·√3·σ_r + θ_f.

The autopilot test feeds noise-free raw samples with chosen stamps on Zenoh, in
real time (250 Hz), so every outgoing message is matched exactly to its homed
pose by ``usec`` = round(stamp · 1e6). The rate limiter runs on the pose stamps,
with a wall-clock guard that a real-time feed does not reach unless the service
stalls; so the test checks what holds whatever the scheduling (never early on
the stamp grid, never more than the grid allows, strictly increasing ``usec``)
and that the output keeps up; the exact decimation is proven by the sender's own
tests (tests/io) on an injected clock.
"""

from __future__ import annotations

import itertools
import math
import re
import socket
import subprocess
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import orjson
import pytest
import zenoh
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc
from scipy.spatial.transform import Rotation

from support.processes import LoggedProcess
from support.service import CLI, ServiceProcess
from support.sessions import Collector, SessionFactory, free_port, get_json_when_ready, wait_until
from tracker_homing.core.rotations import Quat, Vec3
from tracker_homing.core.samples import MAX_ABS_POSITION_M
from tracker_homing.sim.simulator import MavlinkSink, SimSample, SimTruth, SimulatedTracker
from tracker_homing.wire.mavlink_codec import check_convention, encode_rexygen, encode_standard

Array = npt.NDArray[np.float64]

TRACKER = "vive1"
WAIT_S = 15.0
NOISE_MM = 0.3
NOISE_DEG = 0.05
AVG = 20
K_SIGMA = 5.0
SIGMA_P = NOISE_MM * 1e-3
SIGMA_R = math.radians(NOISE_DEG)
USEC0 = 1_700_000_000_000_000  # usec of the test's own MAVLink frames

# Taught points in F_c [m] (any orientation) and the checks' poses.
P1 = (0.0, 0.0, 0.0)
P2 = (0.5, 0.0, 0.0)
P3 = (0.1, 0.4, 0.0)  # 0.4 m from the X axis
CHECK_POSES = [
    ((0.2, -0.1, 0.3), (40.0, -25.0, 70.0)),  # zyx degrees of R_c,tr
    ((-0.3, 0.25, -0.1), (-120.0, 10.0, -160.0)),
]
THETA_F = K_SIGMA * math.sqrt(3.0) * SIGMA_P * math.sqrt(2.0 / AVG) / min(0.5, 0.4)
POS_SAMPLE = K_SIGMA * math.sqrt(3.0) * SIGMA_P * (1.0 + 1.0 / math.sqrt(AVG))
ROT_SAMPLE = K_SIGMA * math.sqrt(3.0) * SIGMA_R

# ENU world / FLU body -> NED / FRD, as documented (both are involutions).
T_WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
T_BODY = np.diag([1.0, -1.0, -1.0])


# ---------------------------------------------------------------------- helpers
def rot(zyx_deg: tuple[float, float, float]) -> Rotation:
    return Rotation.from_euler("ZYX", zyx_deg, degrees=True)


def quat_of(r: Rotation) -> Quat:
    x, y, z, w = (float(v) for v in r.as_quat())
    return (w, x, y, z)


def matrix_of_doc(orientation: dict[str, float]) -> Array:
    o = orientation
    matrix: Array = Rotation.from_quat([o["x"], o["y"], o["z"], o["w"]]).as_matrix()
    return matrix


def angle_between(a: Array, b: Array) -> float:
    return float(Rotation.from_matrix(a.T @ b).magnitude())


def usec_of(stamp: float) -> int:
    return round(stamp * 1e6)


def mavlink_in_port(service: ServiceProcess) -> int:
    line = service.wait_for_log("MAVLink in on")
    match = re.search(r"bound [^ ]+:(\d+),", line)
    assert match, line
    return int(match.group(1))


def start_service(folder: Path, args: list[str]) -> ServiceProcess:
    service = ServiceProcess(folder, args).start()
    service.wait_for_log(f"serving {TRACKER} under")
    return service


def status(session: zenoh.Session) -> dict[str, Any]:
    replies = get_json_when_ready(session, f"tracker/{TRACKER}/status")
    ok, doc = replies[0]
    assert ok, doc
    assert isinstance(doc, dict)
    return doc


def held_command(
    session: zenoh.Session, name: str, feed: Callable[[], object] = lambda: None
) -> dict[str, Any]:
    """Run ``name`` as a query; once the service is averaging, ``feed()`` the samples."""
    handler = session.get(f"tracker/{TRACKER}/cmd/{name}", timeout=WAIT_S)
    if name in ("teach", "zero"):
        wait_until(
            lambda: (status(session).get("pending") or {}).get("command") == name,
            WAIT_S,
            what=f"{name} averaging to start",
        )
    feed()
    replies = []
    for reply in handler:
        ok = reply.ok is not None
        sample = reply.ok if reply.ok is not None else reply.err
        replies.append((ok, orjson.loads(sample.payload.to_bytes())))
    assert len(replies) == 1, replies
    ok, doc = replies[0]
    assert ok, doc
    assert isinstance(doc, dict)
    return doc


@pytest.fixture
def udp() -> Iterator[socket.socket]:
    """A sending socket (unbound)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield sock
    sock.close()


def receive_frames(sock: socket.socket) -> list[Any]:
    """The frames of one datagram, parsed by pymavlink as an autopilot would."""
    data = sock.recv(65535)
    frames = mavlink2.MAVLink(None).parse_buffer(data) or []
    assert frames and all(f.get_type() != "BAD_DATA" for f in frames), data
    return list(frames)


def receive_poses(sock: socket.socket) -> list[Any]:
    """The VISION_POSITION_ESTIMATEs of one datagram (a HEARTBEAT's gives none)."""
    return [f for f in receive_frames(sock) if f.get_type() != "HEARTBEAT"]


def drain(sock: socket.socket) -> None:
    sock.settimeout(0.0)
    try:
        while True:
            sock.recv(65535)
    except BlockingIOError:
        pass
    finally:
        sock.settimeout(WAIT_S)


# ---------------------------------------------------------------------- simulator in, homing
def strict_v1_frame(sample: SimSample, convention: str, seq: int) -> bytes:
    """A MAVLink 1 frame from pymavlink's v1.0 dialect: base payload only (no covariance)."""
    packer = mavlink1.MAVLink(None, srcSystem=1, srcComponent=197)
    packer.seq = seq & 0xFF
    scale = 1000.0 if convention == "rexygen" else 1.0
    w, x, y, z = sample.orientation
    yaw, pitch, roll = Rotation.from_quat([x, y, z, w]).as_euler("ZYX")
    px, py, pz = (v * scale for v in sample.position)
    msg = mavlink1.MAVLink_vision_position_estimate_message(
        usec_of(sample.stamp), px, py, pz, roll, pitch, yaw
    )
    return bytes(msg.pack(packer))


@dataclass
class SimRig:
    """The in-process simulator (paused: every sample is sent by the test) and its service."""

    session: zenoh.Session
    sim: SimulatedTracker
    homed: Collector

    def sync(self, accepted: int | None = None) -> dict[str, Any]:
        """Wait until the service has accepted ``accepted`` samples (default: all sent)."""
        target = self.sim.samples_sent if accepted is None else accepted
        return wait_until(
            lambda: (doc := status(self.session))["samples"]["accepted"] == target and doc,
            WAIT_S,
            what=f"{target} accepted samples",
        )

    def teach(self, position: Vec3, zyx_deg: tuple[float, float, float]) -> dict[str, Any]:
        self.sim.move_to(position, quat_of(rot(zyx_deg)))
        self.sync()  # nothing from the old pose is still in flight
        return held_command(self.session, "teach", lambda: self.sim.send_samples(AVG))

    def homed_of(self, samples: list[SimSample]) -> list[dict[str, Any]]:
        """The homed poses of ``samples``, matched by usec."""
        wanted = {usec_of(s.stamp) for s in samples}
        last = usec_of(samples[-1].stamp)
        self.homed.wait_for_match(
            lambda r: usec_of(r.json()["stamp"]) == last, WAIT_S, what="the last homed pose"
        )
        docs = [d for d in self.homed.values() if usec_of(d["stamp"]) in wanted]
        assert len(docs) == len(samples)
        return docs


def check_against_truth(
    docs: list[dict[str, Any]], position: Vec3, zyx_deg: tuple[float, float, float]
) -> None:
    r_expected = rot(zyx_deg).as_matrix()
    bound_p = POS_SAMPLE + THETA_F * float(np.linalg.norm(position))
    for doc in docs:
        assert doc["frame"] == "homed" and doc["home_done"]
        p = doc["position"]
        error_p = float(np.linalg.norm(np.array([p["x"], p["y"], p["z"]]) - np.array(position)))
        assert error_p <= bound_p, (error_p, bound_p)
        error_r = angle_between(matrix_of_doc(doc["orientation"]), r_expected)
        assert error_r <= ROT_SAMPLE + THETA_F, (error_r, ROT_SAMPLE + THETA_F)


@pytest.mark.parametrize(
    ("convention", "version"), [("rexygen", 2), ("rexygen", 1), ("standard", 2), ("standard", 1)]
)
def test_simulator_over_mavlink_homes_the_tracker(
    tmp_path: Path, zsession: SessionFactory, udp: socket.socket, convention: str, version: int
) -> None:
    args = ["--mavlink-in", "udpin:127.0.0.1:0", "--avg-samples", str(AVG)]
    if convention == "standard":
        args += ["--mavlink-convention", "standard"]  # rexygen is the default
    with start_service(tmp_path, args) as service:
        port = mavlink_in_port(service)
        session = zsession("client", connect=[service.endpoint])
        sink = MavlinkSink(f"udpout:127.0.0.1:{port}", check_convention(convention), version)
        sim = SimulatedTracker(
            None, TRACKER, noise_mm=NOISE_MM, noise_deg=NOISE_DEG, seed=11, extra_sinks=[sink]
        )
        with Collector(session, f"tracker/{TRACKER}/homed") as homed, sim:
            sim.pause()
            rig = SimRig(session, sim, homed)
            assert rig.teach(P1, (10.0, 20.0, 30.0))["point"] == 1
            assert rig.teach(P2, (-50.0, 5.0, 0.0))["point"] == 2
            assert rig.teach(P3, (170.0, -60.0, 90.0))["point"] == 3
            doc = rig.sync()
            assert doc["home_done"] and doc["teach_point_order"] == 3
            assert doc["samples"]["rejected"] == 0

            # The taught frame is the hidden one.
            replies = get_json_when_ready(session, f"tracker/{TRACKER}/calibration")
            r_bc = np.array(replies[0][1]["homing"]["r_bc"])
            assert angle_between(r_bc, np.array(sim.truth.r_bc)) <= THETA_F

            for position, zyx in CHECK_POSES:
                sim.move_to(position, quat_of(rot(zyx)))
                check_against_truth(rig.homed_of(sim.send_samples(30)), position, zyx)

            # Strict MAVLink 1 (no extension fields): standard fits, REXYGEN has no matrix.
            position, zyx = CHECK_POSES[0]
            sim.move_to(position, quat_of(rot(zyx)))
            before = rig.sync()
            strict = [sim.sample() for _ in range(7)]
            for i, sample in enumerate(strict):
                udp.sendto(strict_v1_frame(sample, convention, i), ("127.0.0.1", port))
            closing = sim.send_samples(1)
            if convention == "rexygen":
                rig.homed_of(closing)
                after = rig.sync(before["samples"]["accepted"] + 1)
                assert after["samples"]["rejected_by_reason"] == {"mavlink_no_rotation": 7}
            else:
                check_against_truth(rig.homed_of(strict + closing), position, zyx)
                after = rig.sync(before["samples"]["accepted"] + 8)
                assert after["samples"]["rejected"] == 0
        assert sink.sent == sim.samples_sent - len(strict) and sink.errors == 0


# ---------------------------------------------------------------------- flood of bad datagrams
def test_flood_of_malformed_datagrams_is_counted_and_good_ones_pass(
    tmp_path: Path, zsession: SessionFactory, udp: socket.socket
) -> None:
    rng = np.random.default_rng(5)
    r_ok = rot((30.0, 20.0, 10.0))
    q_ok = quat_of(r_ok)

    def good(i: int) -> bytes:
        return encode_rexygen((0.001 * i, 0.2, -0.3), q_ok, USEC0 + i, seq=i)

    def garbage() -> bytes:
        raw = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        return raw.replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")  # no start byte

    def bad_crc() -> bytes:
        frame = bytearray(good(0))
        frame[-1] ^= 0xFF
        return bytes(frame)

    packer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=197)
    heartbeat = bytes(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(packer))
    unknown_id = bytearray(heartbeat)
    unknown_id[7:10] = b"\x56\x34\x12"  # message id 0x123456: unknown to pymavlink
    attitude_v1 = bytes(
        mavlink2.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(
            packer, force_mavlink1=True
        )
    )
    scaled = ((2.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    mirror = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0))

    def rexygen_cov(cov: list[float]) -> bytes:
        msg = mavlink2.MAVLink_vision_position_estimate_message(
            1, 1.0, 2.0, 3.0, 0, 0, 0, cov + [0.0] * 12, 0
        )
        return bytes(msg.pack(packer))

    identity = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    cov_nan = rexygen_cov([*identity[:4], math.nan, *identity[5:]])
    huge = 3.4e38  # float32's largest: finite, and no rotation
    cov_huge = rexygen_cov([huge, huge, 0.0, huge, -huge, 0.0, 0.0, 0.0, 1.0])
    far = 2.0 * MAX_ABS_POSITION_M

    def foreign_flag() -> bytes:  # an incompatibility flag nobody knows, with a good CRC
        frame = bytearray(good(0))
        frame[2] = 0x02
        crc = x25crc(bytes(frame[1:-2]))
        crc.accumulate(bytes([mavlink2.MAVLink_vision_position_estimate_message.crc_extra]))
        frame[-2:] = crc.crc.to_bytes(2, "little")
        return bytes(frame)

    m_ok = r_ok.as_matrix()
    signer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=197)
    signer.signing.secret_key = bytes(range(32))  # a key the service does not have
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = 1

    def signed_good(i: int) -> bytes:  # the same pose as good(i), signed (MAVLink 2)
        cov = [float(v) for v in m_ok.reshape(9)] + [0.0] * 12
        xyz_mm = (1000.0 * 0.001 * i, 200.0, -300.0)
        msg = mavlink2.MAVLink_vision_position_estimate_message(USEC0 + i, *xyz_mm, 0, 0, 0, cov, 0)
        return bytes(msg.pack(signer))

    kinds: list[tuple[str, Callable[[], bytes]]] = [
        ("bad_frame", garbage),
        ("bad_frame", lambda: b""),
        ("bad_frame", lambda: good(0)[:20]),  # truncated
        ("bad_crc", bad_crc),
        ("other_message", lambda: heartbeat),
        ("other_message", lambda: bytes(unknown_id)),
        ("other_message", lambda: attitude_v1),
        ("non_finite", lambda: encode_rexygen((math.nan, 0.0, 0.0), q_ok, 1)),
        ("non_finite", lambda: encode_rexygen((0.0, 0.0, math.inf), q_ok, 1)),
        ("non_finite", lambda: cov_nan),
        ("non_finite", lambda: encode_rexygen((0.0, math.nan, 0.0), q_ok, 1)),  # one coordinate
        ("bad_position", lambda: encode_rexygen((far, 0.0, 0.0), q_ok, 1)),
        ("bad_position", lambda: encode_rexygen((0.0, 0.0, -far), q_ok, 1)),
        ("not_rotation", lambda: cov_huge),
        ("bad_frame", foreign_flag),
        ("not_rotation", lambda: encode_rexygen((0.0, 0.0, 0.0), scaled, 1)),
        ("not_rotation", lambda: encode_rexygen((0.0, 0.0, 0.0), mirror, 1)),
        ("no_rotation", lambda: rexygen_cov([0.0] * 9)),
        ("no_rotation", lambda: encode_standard((0.0, 0.0, 0.0), q_ok, 1)),  # cov[0] NaN
    ]
    bad_per_batch, batches = 60, 12
    args = ["--mavlink-in", "udpin:127.0.0.1:0"]
    with start_service(tmp_path, args) as service:
        address = ("127.0.0.1", mavlink_in_port(service))
        session = zsession("client", connect=[service.endpoint])
        expected: Counter[str] = Counter()
        goods = 0
        with Collector(session, f"tracker/{TRACKER}/homed") as homed:
            status(session)  # replied after our subscriber's declaration (same link, in order)
            for _batch in range(batches):  # batches keep the socket buffer far from full
                for _ in range(bad_per_batch):
                    reason, make = kinds[int(rng.integers(len(kinds)))]
                    udp.sendto(make(), address)
                    expected[f"mavlink_{reason}"] += 1
                    if rng.random() < 0.2:  # a good pose: plain, signed, or after a cut frame
                        variant = int(rng.integers(3))
                        if variant == 0:
                            udp.sendto(good(goods), address)
                        elif variant == 1:
                            udp.sendto(signed_good(goods), address)
                        else:
                            udp.sendto(good(goods)[:20] + good(goods), address)
                            expected["mavlink_bad_crc"] += 1  # the cut frame runs into the good
                        goods += 1
                udp.sendto(good(goods) + good(goods + 1), address)  # two frames, one datagram
                goods += 2
                last = USEC0 + goods - 1
                homed.wait_for_match(
                    lambda r: usec_of(r.json()["stamp"]) == last,  # noqa: B023 -- used at once
                    WAIT_S,
                    what="the batch's last good pose",
                )
            doc = status(session)
            assert doc["samples"]["accepted"] == goods == homed.count
            assert doc["samples"]["rejected_by_reason"] == dict(expected)
            assert doc["samples"]["rejected"] == sum(expected.values())
            assert doc["mavlink_unrouted"] == {}
            assert set(expected) == {f"mavlink_{reason}" for reason, _ in kinds}
            for i, item in enumerate(homed.values()):  # every good pose, in order, intact
                assert usec_of(item["stamp"]) == USEC0 + i
                p = item["position"]
                assert (p["x"], p["y"], p["z"]) == pytest.approx((0.001 * i, 0.2, -0.3), abs=1e-7)
                assert angle_between(matrix_of_doc(item["orientation"]), r_ok.as_matrix()) < 1e-6


# ---------------------------------------------------------------------- one set of checks
@pytest.mark.parametrize("path", ["mavlink", "zenoh"])
def test_every_input_path_applies_the_same_sample_checks(
    tmp_path: Path, zsession: SessionFactory, udp: socket.socket, path: str
) -> None:
    """A pose beyond MAX_ABS_POSITION_M, or a matrix that is not a rotation, is refused for
    the same reason whether it comes as MAVLink or as a Zenoh raw sample (MAVLink's reasons
    are counted with a ``mavlink_`` prefix); a pose within the bound passes either way."""
    far = 2.0 * MAX_ABS_POSITION_M  # 2e7 m with the bound at 1e7 m
    eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    scaled = ((1.01, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    bad: list[tuple[Vec3, tuple[Vec3, Vec3, Vec3]]] = [
        ((far, 0.0, 0.0), eye),
        ((0.1, -far, 0.2), eye),
        ((0.0, 0.0, far), eye),
        ((0.1, 0.2, 0.3), scaled),
    ]
    inside = (0.5 * MAX_ABS_POSITION_M, 0.2, 0.3)
    with start_service(tmp_path, ["--mavlink-in", "udpin:127.0.0.1:0"]) as service:
        address = ("127.0.0.1", mavlink_in_port(service))
        session = zsession("client", connect=[service.endpoint])
        publisher = session.declare_publisher(
            f"tracker/{TRACKER}/raw", congestion_control=zenoh.CongestionControl.BLOCK
        )

        def send(position: Vec3, matrix: tuple[Vec3, Vec3, Vec3], usec: int) -> None:
            if path == "mavlink":
                udp.sendto(encode_rexygen(position, matrix, usec), address)
            else:
                doc = {
                    "position": dict(zip("xyz", position, strict=True)),
                    "rotmat": [list(row) for row in matrix],
                    "stamp": usec * 1e-6,
                }
                publisher.put(orjson.dumps(doc))

        with Collector(session, f"tracker/{TRACKER}/homed") as homed:
            status(session)  # replied after our subscriber's declaration (same link, in order)
            for position, matrix in bad:
                send(position, matrix, USEC0)
            send(inside, eye, USEC0 + 1)
            send((0.1, 0.2, 0.3), eye, USEC0 + 2)  # in order after the others: all handled
            homed.wait_for_match(
                lambda r: usec_of(r.json()["stamp"]) == USEC0 + 2, WAIT_S, what="the good pose"
            )
            doc = status(session)
        prefix = "mavlink_" if path == "mavlink" else ""
        assert doc["samples"]["rejected_by_reason"] == {
            f"{prefix}bad_position": 3,
            f"{prefix}not_rotation": 1,
        }
        assert doc["samples"]["accepted"] == homed.count == 2


# ---------------------------------------------------------------------- heartbeat
def test_heartbeat_from_start_until_exit(tmp_path: Path, autopilot: socket.socket) -> None:
    """With --mavlink-out the component announces itself at 1 Hz from the start, before
    any homed pose (none: nothing is homed), and stops when the service exits."""
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    arrivals: list[float] = []
    with start_service(tmp_path, ["--mavlink-out", out]) as service:
        drain(autopilot)  # count from a heartbeat seen as it arrives, not one queued
        deadline = time.monotonic() + WAIT_S
        while not arrivals or arrivals[-1] < arrivals[0] + 3.5:
            assert time.monotonic() < deadline, arrivals
            frames = receive_frames(autopilot)  # WAIT_S timeout each
            arrivals.append(time.monotonic())
            assert [f.get_type() for f in frames] == ["HEARTBEAT"]
            (beat,) = frames
            assert (beat.get_srcSystem(), beat.get_srcComponent()) == (1, 197)
            assert beat.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
            assert beat.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
            assert beat.system_status == mavlink2.MAV_STATE_ACTIVE
        assert service.stop() == 0
    window = [t for t in arrivals if t < arrivals[0] + 3.5]
    assert len(window) in (3, 4), [t - arrivals[0] for t in arrivals]
    drain(autopilot)  # what was sent before the exit
    autopilot.settimeout(2.5)  # two periods and more: nothing after the exit
    with pytest.raises(TimeoutError):
        autopilot.recv(65535)


# ---------------------------------------------------------------------- autopilot out
T0 = 1_700_000_000.0
DT = 0.004  # 250 Hz input


@dataclass
class Feeder:
    """Noise-free raw samples on Zenoh with chosen stamps; remembers what each should cause."""

    publisher: zenoh.Publisher
    truth: SimTruth
    stamp: float = T0
    seq: int = 0
    expected_counter: dict[int, int | None] = field(default_factory=dict)  # usec -> counter
    counter: int | None = None  # reset_counter in force; None while not homed
    gap_s: float = 0.0  # a pause still to be kept before the next sample [s]

    def pause(self, seconds: float) -> None:
        """A gap in the feed, in stamp time and in wall time (kept by the next ``send``)."""
        self.stamp += seconds
        self.gap_s += seconds

    def send(self, n: int, pose: Callable[[int], tuple[Vec3, Rotation]]) -> list[float]:
        """Publish ``n`` samples at 250 Hz of wall time (pacing, not a wait for an outcome)."""
        stamps = []
        start, self.gap_s = time.monotonic() + self.gap_s, 0.0
        for i in range(n):
            delay = start + i * DT - time.monotonic()
            if delay > 0.0:
                time.sleep(delay)
            self.stamp += DT
            p_c, r_c = pose(i)
            p_b, q_b = self.truth.to_base(p_c, quat_of(r_c))
            w, x, y, z = q_b
            doc = {
                "position": dict(zip("xyz", p_b, strict=True)),
                "orientation": {"x": x, "y": y, "z": z, "w": w},
                "stamp": self.stamp,
                "seq": self.seq,
            }
            self.publisher.put(orjson.dumps(doc))
            self.expected_counter[usec_of(self.stamp)] = self.counter
            self.seq += 1
            stamps.append(self.stamp)
        return stamps

    def still(self, position: Vec3, zyx: tuple[float, float, float]) -> Callable[[int], Any]:
        return lambda _i: (position, rot(zyx))


def moving(i: int) -> tuple[Vec3, Rotation]:
    return (0.1 + 0.002 * i, 0.05 - 0.001 * i, 0.2), rot((10.0 + 0.3 * i, 5.0, -3.0 - 0.2 * i))


def undo_frame(msg: Any, frame: str) -> tuple[Array, Array]:
    """(p_c [m], R_c,tr) of an outgoing message, undoing the documented frame conversion."""
    p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
    r = Rotation.from_euler("ZYX", [msg.yaw, msg.pitch, msg.roll]).as_matrix()
    if frame == "enu-to-ned":
        return T_WORLD @ p, T_WORLD @ r @ T_BODY
    return p, r


def check_grid(sent: list[float], burst: list[float], rate_hz: float) -> None:
    """Stamps sent from a burst keep to the limiter's grid of period 1/rate: the first is
    the burst's first (after a gap in stamps and in wall time the grid restarts and the
    wall-clock guard has its tokens back), the k-th is never before slot t0 + k/rate, so
    no more go out than the grid has slots. How many of the slots are used depends on
    the wall-clock guard when the loaded service stalls and catches up, so it is not
    asserted here (the sender's own tests do, on an injected clock)."""
    period = 1.0 / rate_hz
    slots = math.floor((burst[-1] - burst[0]) * rate_hz) + 1
    assert sent and sent[0] == burst[0]
    assert all(b > a for a, b in itertools.pairwise(sent))
    for k, stamp in enumerate(sent):
        # 1e-5 s: stamps near 1.7e9 s are doubles 2.4e-7 s apart, and at 50 Hz every slot
        # coincides with a 250 Hz sample, so rounding picks that sample or the next.
        assert stamp >= burst[0] + k * period - 1e-5, (k, stamp - burst[0] - k * period)
    assert len(sent) <= slots
    assert len(sent) < len(burst)  # the limiter did drop


@pytest.mark.parametrize(("frame", "rate_hz"), [("enu-to-ned", 30.0), ("none", 50.0)])
def test_autopilot_receives_the_homed_pose(
    tmp_path: Path,
    zsession: SessionFactory,
    autopilot: socket.socket,
    frame: str,
    rate_hz: float,
) -> None:
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    args = ["--mavlink-out", out, "--avg-samples", "10"]
    if frame != "enu-to-ned":  # the defaults: enu-to-ned, 30 Hz
        args += ["--mavlink-out-frame", frame]
    if rate_hz != 30.0:
        args += ["--mavlink-out-rate", str(rate_hz)]
    m = rot((-70.0, 15.0, 120.0)).as_matrix().tolist()
    truth = SimTruth(r_bc=(tuple(m[0]), tuple(m[1]), tuple(m[2])), p_bc=(1.2, -0.4, 0.9))
    with start_service(tmp_path, args) as service:
        service.wait_for_log("MAVLink out to")
        session = zsession("client", connect=[service.endpoint])
        publisher = session.declare_publisher(
            f"tracker/{TRACKER}/raw", congestion_control=zenoh.CongestionControl.BLOCK
        )
        feed = Feeder(publisher, truth)
        bursts: list[list[float]] = []
        with Collector(session, f"tracker/{TRACKER}/homed") as homed:
            status(session)  # replied after our subscriber's declaration (same link, in order)

            def all_handled() -> None:
                wait_until(
                    lambda: status(session)["samples"]["accepted"] == feed.seq,
                    WAIT_S,
                    what="every raw sample accepted",
                )

            def command(name: str, n: int = 10, pose: Any = None) -> dict[str, Any]:
                pose = pose or feed.still((0.1, 0.1, 0.1), (0.0, 0.0, 0.0))
                # A command may overtake raw samples still queued in the service (another
                # Zenoh callback): let every sample be handled first.
                all_handled()
                return held_command(session, name, lambda: feed.send(n, pose))

            def home(counter_after: int) -> None:
                command("teach", pose=feed.still(P1, (10.0, 0.0, 0.0)))
                command("teach", pose=feed.still(P2, (20.0, 0.0, 0.0)))
                assert command("teach", pose=feed.still(P3, (30.0, 0.0, 0.0)))["point"] == 3
                feed.counter = counter_after

            def burst(n: int) -> None:
                # After a command's reply every sample is handled; a gap of 0.1 s then
                # restarts the limiter's grid at the next pose and refills its tokens.
                feed.pause(0.1)
                bursts.append(feed.send(n, moving))

            feed.send(20, moving)  # raw frame: nothing goes out
            home(counter_after=1)  # reset_counter 0 -> 1 (saved homing)
            burst(250)
            command("zero")
            feed.counter = 2
            burst(50)
            home(counter_after=3)  # a new sequence while homed: old homing (and 2) until P3
            burst(50)
            command("reset", 0)
            feed.counter = None  # not homed: nothing goes out (the counter is 4)
            burst(50)
            command("load", 0)
            feed.counter = 5
            burst(50)
            all_handled()
            feed.pause(0.1)  # the closing pose goes out: after a gap, and its token is back
            closing = usec_of(feed.send(1, moving)[0])

            messages: list[Any] = []
            deadline = time.monotonic() + WAIT_S
            while not messages or messages[-1].usec != closing:
                assert time.monotonic() < deadline, "the closing pose did not go out"
                messages += receive_poses(autopilot)
            homed.wait_for_match(
                lambda r: usec_of(r.json()["stamp"]) == closing, WAIT_S, what="the closing pose"
            )
            doc = status(session)
        assert doc["mavlink_out"]["sent"] == len(messages)  # none lost, none unseen
        assert doc["mavlink_out"]["errors"] == 0
        assert doc["mavlink_out"]["out_of_order"] == doc["mavlink_out"]["clock_resets"] == 0
        assert doc["mavlink_out"]["heartbeats"] >= 1
        assert doc["mavlink_out"]["reset_counter"] == 5
        assert doc["mavlink_out"]["frame"] == frame

        by_usec = {usec_of(d["stamp"]): d for d in homed.values()}
        assert len(by_usec) == homed.count == feed.seq
        for msg in messages:
            assert msg.get_type() == "VISION_POSITION_ESTIMATE" and msg.get_msgbuf()[0] == 0xFD
            assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 197)
            assert math.isnan(msg.covariance[0]) and not any(msg.covariance[1:])
            pose = by_usec[msg.usec]  # the homed pose of the same sample, exactly
            assert pose["home_done"] and pose["frame"] == "homed"
            assert msg.reset_counter == feed.expected_counter[msg.usec]
            p_c, r_c = undo_frame(msg, frame)
            want = np.array([pose["position"][k] for k in "xyz"])
            assert np.array_equal(p_c, want.astype(np.float32).astype(np.float64))
            np.testing.assert_allclose(r_c, np.array(pose["rotmat"]), rtol=0, atol=1e-6)
        counters = [msg.reset_counter for msg in messages]
        assert counters == sorted(counters) and set(counters) == {1, 2, 3, 5}
        sent = [msg.usec for msg in messages]
        for stamps in bursts:
            in_burst = {usec_of(s) for s in stamps}
            sent_stamps = [by_usec[u]["stamp"] for u in sent if u in in_burst]
            if feed.expected_counter[usec_of(stamps[0])] is None:
                assert sent_stamps == []
            else:
                check_grid(sent_stamps, stamps, rate_hz)


# ---------------------------------------------------------------------- the bridge
def cli_process(*args: str) -> LoggedProcess:
    """A `tracker-homing` subprocess whose stderr lines are collected."""
    return LoggedProcess([*CLI, *args])


@pytest.mark.parametrize("convention", ["rexygen", "standard"])
def test_mavlink_bridge_publishes_raw_samples(
    zsession: SessionFactory, udp: socket.socket, convention: str
) -> None:
    port = free_port()
    session = zsession("peer", listen=[f"tcp/127.0.0.1:{port}"])
    encode = encode_rexygen if convention == "rexygen" else encode_standard
    r1 = rot((35.0, -40.0, 100.0))
    r2 = rot((-150.0, 80.0, -20.0))
    p1_m = (0.123456, -1.5, 2.25)
    p2_m = (-0.75, 0.333333, 0.0)
    with (
        Collector(session, "tracker/vive1/raw") as raw1,
        Collector(session, "tracker/vive2/raw") as raw2,
    ):
        bridge = cli_process(
            "mavlink-bridge",
            "--mavlink-in",
            "udpin:127.0.0.1:0",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--convention",
            convention,
            "--mavlink-tracker",
            "1:197=vive1",
            "--mavlink-tracker",
            "2:*=vive2",
        )
        try:
            address = (
                "127.0.0.1",
                int(bridge.wait_for_match(r"bound [^ ]+:(\d+),", WAIT_S).group(1)),
            )

            def probe() -> bool:  # until the bridge knows our subscriber
                udp.sendto(encode((0.0, 0.0, 0.0), r1.as_matrix(), 5), address)
                return raw1.count > 0

            wait_until(probe, WAIT_S, interval_s=0.05, what="the bridge to publish")
            for i in range(5):
                usec = USEC0 + i
                udp.sendto(encode(p1_m, r1.as_matrix(), usec, compid=197), address)
                udp.sendto(encode(p2_m, quat_of(r2), usec, sysid=2, compid=9), address)
            udp.sendto(encode(p1_m, quat_of(r1), 1, sysid=3), address)  # not mapped
            udp.sendto(b"garbage", address)
            udp.sendto(encode(p1_m, quat_of(r1), USEC0 + 5, compid=197), address)
            raw1.wait_for_match(lambda r: usec_of(r.json()["stamp"]) == USEC0 + 5, WAIT_S)
            raw2.wait_for(5, WAIT_S)
        finally:
            code, err = bridge.stop(timeout_s=WAIT_S), bridge.log()
        assert code == 0, err
        assert "'unknown_sender': 1" in err and "'bad_frame': 1" in err, err
        scale = 1000.0 if convention == "rexygen" else 1.0
        docs1 = [d for d in raw1.values() if d["stamp"] > 1.0]  # not the probes (usec 5)
        assert len(docs1) == 6 and raw2.count == 5
        for docs, p_m, r in ((docs1, p1_m, r1), (raw2.values(), p2_m, r2)):
            for i, doc in enumerate(docs):
                want = [float(np.float32(v * scale)) / scale for v in p_m]  # float32 on the wire
                assert [doc["position"][k] for k in "xyz"] == want
                assert angle_between(matrix_of_doc(doc["orientation"]), r.as_matrix()) < 1e-6
                assert doc["stamp"] == (USEC0 + i) * 1e-6
        assert [d["seq"] for d in raw1.values()] == list(range(1, raw1.count + 1))
        assert [d["seq"] for d in raw2.values()] == [1, 2, 3, 4, 5]


def test_bridge_service_and_sim_refuse_bad_mavlink_options(tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [*CLI, *args], capture_output=True, text=True, timeout=WAIT_S, check=False
        )

    bridge = run("mavlink-bridge", "--mavlink-in", "udp:127.0.0.1:1")
    assert bridge.returncode == 2 and "expected udpin:HOST:PORT" in bridge.stderr
    bridge = run("mavlink-bridge", "--mavlink-in", "udpin:127.0.0.1:0", "--mavlink-tracker", "1")
    assert bridge.returncode == 2 and "SYSID:COMPID=ID" in bridge.stderr
    serve = ServiceProcess(tmp_path, ["--mavlink-in", "udpin:127.0.0.1:0"])
    for extra in (["--mavlink-tracker", "1:1=nobody"], ["--mavlink-out-tracker", "nobody"]):
        done = run(*serve.command_line()[len(CLI) :], *extra)
        assert done.returncode == 2 and "does not serve" in done.stderr, done.stderr
        assert done.stderr.startswith("tracker-homing: ") and "Traceback" not in done.stderr
    sim = run("sim", "--mavlink-out", "udpout:127.0.0.1:0")
    assert sim.returncode == 2 and "invalid port" in sim.stderr


# ---------------------------------------------------------------------- the simulator CLI
@pytest.mark.parametrize(
    ("convention", "version", "zenoh_raw"), [("standard", 1, False), ("rexygen", 2, True)]
)
def test_sim_cli_sends_mavlink(
    zsession: SessionFactory,
    autopilot: socket.socket,
    convention: str,
    version: int,
    zenoh_raw: bool,
) -> None:
    port = free_port()
    args = [
        "sim",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--rate",
        "200",
        "--seed",
        "3",
        "--mavlink-out",
        f"udpout:127.0.0.1:{autopilot.getsockname()[1]}",
        "--convention",
        convention,
        "--mavlink-version",
        str(version),
    ]
    sim = cli_process(*args, *(["--zenoh-raw"] if zenoh_raw else []))
    target_p, target_zyx = (0.3, -0.2, 0.1), (60.0, -30.0, 15.0)
    try:
        line = sim.wait_for_match(r"publishing (.*) at 200 Hz", WAIT_S).group(1)
        assert (f"tracker/{TRACKER}/raw" in line) == zenoh_raw
        assert f"MAVLink udpout:127.0.0.1:{autopilot.getsockname()[1]}" in line
        session = zsession("client", connect=[f"tcp/127.0.0.1:{port}"])
        with Collector(session, f"tracker/{TRACKER}/raw") as raw:
            truth_doc = get_json_when_ready(session, f"tracker/{TRACKER}/sim/truth")[0][1]
            drain(autopilot)
            w, x, y, z = quat_of(rot(target_zyx))
            goto = {
                "position": dict(zip("xyz", target_p, strict=True)),
                "orientation": {"x": x, "y": y, "z": z, "w": w},
            }
            reply = get_json_when_ready(session, f"tracker/{TRACKER}/sim/goto", goto)[0][1]
            first = reply["seq"] & 0xFF  # samples from this seq on are at the target
            frames: list[Any] = []
            while len(frames) < 20:
                for f in receive_frames(autopilot):
                    if frames or f.get_seq() == first:  # skip those sent before the goto
                        frames.append(f)
            if zenoh_raw:
                raw.wait_for(1, WAIT_S)
            else:
                assert raw.count == 0
    finally:
        code, err = sim.stop(timeout_s=WAIT_S), sim.log()
    assert code == 0, err
    r_bc = np.array(truth_doc["r_bc"])
    p_bc = np.array([truth_doc["p_bc"][k] for k in "xyz"])
    for frame in frames:
        assert frame.get_msgbuf()[0] == (0xFE if version == 1 else 0xFD)
        assert frame.get_type() == "VISION_POSITION_ESTIMATE"
        p_b = np.array([frame.x, frame.y, frame.z])
        if convention == "rexygen":
            p_b /= 1000.0
            r_b = np.array(frame.covariance[:9]).reshape(3, 3)
        else:
            r_b = Rotation.from_euler("ZYX", [frame.yaw, frame.pitch, frame.roll]).as_matrix()
        error_p = float(np.linalg.norm(r_bc.T @ (p_b - p_bc) - np.array(target_p)))
        assert error_p <= K_SIGMA * math.sqrt(3.0) * SIGMA_P + 1e-6  # + float32 of mm
        error_r = angle_between(r_bc.T @ r_b, rot(target_zyx).as_matrix())
        assert error_r <= K_SIGMA * math.sqrt(3.0) * SIGMA_R + 1e-5
