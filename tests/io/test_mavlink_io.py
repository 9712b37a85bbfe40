"""tracker_homing.io.mavlink_udp over real UDP sockets on 127.0.0.1 (free ports from port 0).

The tracker PC is played by pymavlink's own ``MAVLink`` object writing to a UDP
socket; the autopilot by a UDP socket whose datagrams pymavlink parses. Every
wait has a timeout; datagrams on loopback arrive in order, so a good pose sent
last proves every earlier datagram has been handled.
"""

from __future__ import annotations

import itertools
import math
import queue
import random
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2
from scipy.spatial.transform import Rotation

from support.strategies import PROPERTY_SETTINGS
from tracker_homing.core.pacing import CLOCK_RESET_S, WALL_BURST
from tracker_homing.core.rotations import Quat, Vec3, quat_to_matrix
from tracker_homing.io.mavlink_udp import (
    MavlinkReceiver,
    MavlinkSender,
    parse_endpoint,
    parse_tracker_map,
)
from tracker_homing.wire.mavlink_codec import (
    Convention,
    decode_vision_position_estimate,
    ned_to_enu,
)

WAIT_S = 5.0
IDENTITY_COV = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] + [0.0] * 12


@dataclass
class Collector:
    """Callbacks that enqueue, as the service's should."""

    poses: queue.Queue[tuple[str, Vec3, Quat, float]] = field(default_factory=queue.Queue)
    rejects: queue.Queue[tuple[str | None, str]] = field(default_factory=queue.Queue)

    def on_pose(self, tracker: str, position: Vec3, quat: Quat, stamp: float) -> None:
        self.poses.put((tracker, position, quat, stamp))

    def on_reject(self, tracker: str | None, reason: str) -> None:
        self.rejects.put((tracker, reason))

    def pose(self) -> tuple[str, Vec3, Quat, float]:
        return self.poses.get(timeout=WAIT_S)

    def drain_rejects(self) -> Counter[tuple[str | None, str]]:
        out: Counter[tuple[str | None, str]] = Counter()
        while True:
            try:
                out[self.rejects.get_nowait()] += 1
            except queue.Empty:
                return out


class UdpFile:
    """The ``file`` pymavlink's MAVLink object writes to: one datagram per frame."""

    def __init__(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        self.sock, self.addr = sock, addr

    def write(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)


@pytest.fixture
def udp() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield sock
    sock.close()


def start_receiver(
    collector: Collector, convention: Convention = "rexygen", **kw: Any
) -> MavlinkReceiver:
    receiver = MavlinkReceiver(
        "udpin:127.0.0.1:0", collector.on_pose, collector.on_reject, convention=convention, **kw
    )
    receiver.start()
    return receiver


def tracker_pc(
    udp: socket.socket, receiver: MavlinkReceiver, sysid: int = 1, compid: int = 1
) -> Any:
    return mavlink2.MAVLink(UdpFile(udp, receiver.address), srcSystem=sysid, srcComponent=compid)


def ref_matrix(q: Quat) -> Any:
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w]).as_matrix()


# --- endpoint and mapping strings ----------------------------------------------------------


def test_parse_endpoint() -> None:
    assert parse_endpoint("udpin:0.0.0.0:14550", "udpin") == ("0.0.0.0", 14550)
    assert parse_endpoint("udpin:127.0.0.1:0", "udpin") == ("127.0.0.1", 0)
    assert parse_endpoint("udpout:localhost:14551", "udpout") == ("localhost", 14551)
    assert parse_endpoint("udpout:[::1]:14551", "udpout") == ("::1", 14551)
    for bad, match in [
        ("udp:127.0.0.1:14550", "expected udpin:HOST:PORT"),
        ("udpin:14550", "expected udpin:HOST:PORT"),
        ("udpin::14550", "expected udpin:HOST:PORT"),
        ("udpin:127.0.0.1:", "expected udpin:HOST:PORT"),
        ("udpin:127.0.0.1:port", "invalid port"),
        ("udpin:127.0.0.1:70000", "invalid port"),
        ("udpin:127.0.0.1:²", "invalid port"),  # str.isdigit() takes it, int() does not
        ("udpin:127.0.0.1:١٤٥٥٠", "invalid port"),
    ]:
        with pytest.raises(ValueError, match=match):
            parse_endpoint(bad, "udpin")
    with pytest.raises(ValueError, match="invalid port"):
        parse_endpoint("udpout:127.0.0.1:0", "udpout")
    with pytest.raises(ValueError, match="expected udpout"):
        parse_endpoint("udpin:127.0.0.1:1", "udpout")


def test_parse_tracker_map() -> None:
    assert parse_tracker_map(["1:197=vive1", "2:*=vive_2"]) == {
        (1, 197): "vive1",
        (2, None): "vive_2",
    }
    assert parse_tracker_map([]) == {}
    for bad, match in [
        ("1=vive1", "SYSID:COMPID=ID"),
        ("1:2", "SYSID:COMPID=ID"),
        ("a:2=x", "integers"),
        ("1:256=x", "0..255"),
        ("1:2=bad/id", "invalid tracker id"),
    ]:
        with pytest.raises(ValueError, match=match):
            parse_tracker_map([bad])
    with pytest.raises(ValueError, match="duplicate"):
        parse_tracker_map(["1:2=a", "1:2=b"])


def test_bad_endpoints_fail_clearly(udp: socket.socket) -> None:
    udp.bind(("127.0.0.1", 0))
    busy = f"udpin:127.0.0.1:{udp.getsockname()[1]}"
    with pytest.raises(ValueError, match="cannot listen"):
        MavlinkReceiver(busy, lambda *a: None, lambda *a: None)
    with pytest.raises(ValueError, match="cannot resolve"):
        MavlinkSender("udpout:no-such-host.invalid:14550")
    with pytest.raises(ValueError, match="rate"):
        MavlinkSender("udpout:127.0.0.1:14550", max_rate_hz=0.0)


# --- receiver ------------------------------------------------------------------------------


def test_rexygen_over_udp_v1_and_v2(udp: socket.socket) -> None:
    collector = Collector()
    receiver = start_receiver(collector, default_tracker="vive1")
    try:
        mav = tracker_pc(udp, receiver)
        rot = Rotation.from_euler("ZYX", [30.0, -20.0, 10.0], degrees=True)
        cov = [float(v) for v in rot.as_matrix().reshape(9)] + [0.0] * 12
        for force_v1 in (False, True):
            mav.vision_position_estimate_send(
                1_700_000_000_250_000,
                100.0,
                -200.0,
                1500.0,
                9.0,
                9.0,
                9.0,
                cov,
                0,
                force_mavlink1=force_v1,
            )
            tracker, position, quat, stamp = collector.pose()
            assert tracker == "vive1"
            assert position == (0.1, -0.2, 1.5)
            np.testing.assert_allclose(quat_to_matrix(quat), rot.as_matrix(), atol=1e-6)
            assert stamp == 1_700_000_000.25
    finally:
        receiver.stop()
    assert receiver.counts == {}
    assert receiver.datagrams == 2


def test_standard_over_udp_and_receipt_stamp(udp: socket.socket) -> None:
    collector = Collector()
    receiver = start_receiver(collector, "standard", clock=lambda: 12.5)
    try:
        mav = tracker_pc(udp, receiver)
        mav.vision_position_estimate_send(0, 1.0, 2.0, 3.0, 0.0, 0.0, math.pi / 2)
        _tracker, position, quat, stamp = collector.pose()
        assert position == (1.0, 2.0, 3.0)
        h = math.sqrt(0.5)
        np.testing.assert_allclose(quat, (h, 0.0, 0.0, h), atol=1e-7)
        assert stamp == 12.5  # usec 0: the receive clock
        # A strict MAVLink 1 sender (v10 dialect: no extension fields) works in this convention.
        mav1 = mavlink1.MAVLink(UdpFile(udp, receiver.address), srcSystem=1, srcComponent=1)
        mav1.vision_position_estimate_send(3_000_000, 4.0, 5.0, 6.0, 0.0, 0.0, 0.0)
        assert collector.pose()[1:] == ((4.0, 5.0, 6.0), (1.0, 0.0, 0.0, 0.0), 3.0)
    finally:
        receiver.stop()


def test_flood_of_malformed_datagrams(udp: socket.socket) -> None:
    collector = Collector()
    receiver = start_receiver(collector)
    rounds = 25
    try:
        addr = receiver.address
        mav = tracker_pc(udp, receiver, sysid=5, compid=6)
        good = bytes(
            mav.vision_position_estimate_encode(1, 10.0, 20.0, 30.0, 0, 0, 0, IDENTITY_COV).pack(
                mav
            )
        )
        crc_bad = bytearray(good)
        crc_bad[20] ^= 0xFF
        heartbeat = bytes(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav))
        nan_pos = bytes(
            mav.vision_position_estimate_encode(1, math.nan, 0, 0, 0, 0, 0, IDENTITY_COV).pack(mav)
        )
        scaled = [2.0 * v for v in IDENTITY_COV]
        not_rot = bytes(mav.vision_position_estimate_encode(1, 0, 0, 0, 0, 0, 0, scaled).pack(mav))
        mav1 = mavlink1.MAVLink(None, srcSystem=5, srcComponent=6)
        short_v1 = bytes(mav1.vision_position_estimate_encode(1, 0, 0, 0, 0, 0, 0).pack(mav1))
        bad = [
            (b"", "bad_frame"),
            (b"GET / HTTP/1.0\r\n\r\n", "bad_frame"),
            (good[:25], "bad_frame"),
            (bytes(crc_bad), "bad_crc"),
            (heartbeat, "other_message"),
            (nan_pos, "non_finite"),
            (not_rot, "not_rotation"),
            (short_v1, "no_rotation"),
        ]
        rng = np.random.default_rng(7)
        for i in range(rounds):
            for j in rng.permutation(len(bad)):
                udp.sendto(bad[j][0], addr)
            udp.sendto(good, addr)
            tracker, position, _q, _stamp = collector.pose()
            assert (tracker, position) == ("vive1", (0.01, 0.02, 0.03)), i
        expected = Counter({("vive1", reason): rounds for _d, reason in bad})
        expected["vive1", "bad_frame"] = 3 * rounds
        assert collector.drain_rejects() == expected
        assert collector.poses.empty()
        assert receiver.counts == Counter({reason: n for (_t, reason), n in expected.items()})
    finally:
        receiver.stop()


def test_tracker_mapping(udp: socket.socket) -> None:
    collector = Collector()
    mapping = parse_tracker_map(["1:1=left", "2:*=right"])
    receiver = start_receiver(collector, tracker_map=mapping)
    try:
        for sysid, compid, expect in [(1, 1, "left"), (2, 9, "right"), (2, 1, "right")]:
            tracker_pc(udp, receiver, sysid, compid).vision_position_estimate_send(
                1, 0, 0, 0, 0, 0, 0, IDENTITY_COV
            )
            assert collector.pose()[0] == expect
        # Unknown sender and an undecodable datagram have no tracker; a NaN from "left" is left's.
        tracker_pc(udp, receiver, 3, 1).vision_position_estimate_send(
            1, 0, 0, 0, 0, 0, 0, IDENTITY_COV
        )
        udp.sendto(b"junk", receiver.address)
        tracker_pc(udp, receiver, 1, 1).vision_position_estimate_send(
            1, math.nan, 0, 0, 0, 0, 0, IDENTITY_COV
        )
        mav = tracker_pc(udp, receiver, 1, 1)
        mav.vision_position_estimate_send(1, 0, 0, 0, 0, 0, 0, IDENTITY_COV)
        assert collector.pose()[0] == "left"
        assert collector.drain_rejects() == Counter(
            {(None, "unknown_sender"): 1, (None, "bad_frame"): 1, ("left", "non_finite"): 1}
        )
    finally:
        receiver.stop()


def test_callback_that_raises_does_not_stop_the_receiver(udp: socket.socket) -> None:
    got: queue.Queue[Vec3] = queue.Queue()
    calls = 0

    def on_pose(_tracker: str, position: Vec3, _q: Quat, _stamp: float) -> None:
        nonlocal calls
        calls += 1
        if calls == 1:
            raise RuntimeError("callback bug")
        got.put(position)

    receiver = MavlinkReceiver("udpin:127.0.0.1:0", on_pose, lambda *a: None)
    with receiver:
        mav = tracker_pc(udp, receiver)
        for x in (1000.0, 2000.0):
            mav.vision_position_estimate_send(1, x, 0, 0, 0, 0, 0, IDENTITY_COV)
        assert got.get(timeout=WAIT_S) == (2.0, 0.0, 0.0)


def test_stop_joins_and_closes() -> None:
    collector = Collector()
    receiver = start_receiver(collector)
    thread = receiver._thread
    assert thread is not None and thread.is_alive()
    receiver.stop()
    assert not thread.is_alive()  # stop() joins (within 1 s)
    receiver.stop()  # idempotent
    with pytest.raises(OSError):
        receiver.address  # noqa: B018 -- the socket is closed


# --- sender --------------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def receive(sock: socket.socket) -> Any:
    """The next VISION_POSITION_ESTIMATE, parsed by pymavlink as an autopilot would.

    HEARTBEATs (the sender's own, 1 Hz, from another thread) are skipped."""
    parser = mavlink2.MAVLink(None)
    while True:
        msgs = parser.parse_buffer(sock.recv(65535))
        assert msgs is not None and len(msgs) == 1
        if msgs[0].get_type() != "HEARTBEAT":
            return msgs[0]


@dataclass
class Arrivals:
    """Everything the autopilot socket receives, with the arrival time (monotonic) of each."""

    sock: socket.socket
    poses: list[tuple[float, Any]] = field(default_factory=list)
    heartbeats: list[tuple[float, Any]] = field(default_factory=list)
    others: list[Any] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        self.sock.settimeout(0.05)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        parser = mavlink2.MAVLink(None)
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            now = time.monotonic()
            for msg in parser.parse_buffer(data) or []:
                kind = msg.get_type()
                if kind == "VISION_POSITION_ESTIMATE":
                    self.poses.append((now, msg))
                elif kind == "HEARTBEAT":
                    self.heartbeats.append((now, msg))
                else:
                    self.others.append(msg)

    def wait_for_poses(self, n: int) -> None:
        deadline = time.monotonic() + WAIT_S
        while len(self.poses) < n:
            assert time.monotonic() < deadline, f"{len(self.poses)} of {n} poses arrived"
            time.sleep(0.01)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(WAIT_S)


def most_in_window(times: list[float], window_s: float = 1.0) -> int:
    """The most of ``times`` that fall in any half-open window of ``window_s``."""
    values = np.sort(np.array(times))
    ends = np.searchsorted(values, values + window_s, side="left")
    return int(np.max(ends - np.arange(len(values))))


def test_autopilot_sees_the_homed_pose(autopilot: socket.socket) -> None:
    clock = FakeClock()
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    rot = Rotation.from_euler("ZYX", [50.0, 10.0, -70.0], degrees=True)
    x, y, z, w = (float(v) for v in rot.as_quat())
    q = (w, x, y, z)
    with MavlinkSender(out, clock=clock, sysid=1, compid=197) as sender:
        assert sender.offer((0.5, -1.25, 2.0), q, 1_700_000_000.5)
        msg = receive(autopilot)
    assert msg.get_type() == "VISION_POSITION_ESTIMATE" and msg.get_msgbuf()[0] == 0xFD
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 197)
    assert msg.usec == 1_700_000_000_500_000
    assert math.isnan(msg.covariance[0])
    decoded = decode_vision_position_estimate(msg, "standard")
    assert not isinstance(decoded, str)
    p_enu, r_enu = ned_to_enu(decoded[0], quat_to_matrix(decoded[1]))
    np.testing.assert_allclose(p_enu, (0.5, -1.25, 2.0), atol=1e-7)
    np.testing.assert_allclose(np.array(r_enu), rot.as_matrix(), atol=1e-6)


def test_rate_limit_250_hz_in_30_hz_out(autopilot: socket.socket) -> None:
    clock = FakeClock()
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    offered, input_hz, seconds = 2500, 250.0, 10.0
    sent_at: list[float] = []
    with MavlinkSender(out, clock=clock) as sender:  # default 30 Hz
        for i in range(offered):
            clock.now = 1000.0 + i / input_hz  # a real-time feed: wall time = stamp time
            if sender.offer((float(i), 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), clock.now):
                sent_at.append(clock.now)
                # The autopilot sees this very pose: the newest one, never a queued older one.
                assert receive(autopilot).y == float(i)
        assert sender.sent == len(sent_at) and sender.dropped == offered - len(sent_at)
    assert 30 * seconds <= len(sent_at) <= 30 * seconds + 1
    times = np.array(sent_at)
    for start in np.arange(1000.0, 1000.0 + seconds - 1.0, 0.1):  # every 1-s window
        assert np.count_nonzero((times >= start) & (times < start + 1.0)) <= 31


def test_rate_limit_passes_slow_input_and_restarts_after_gap(autopilot: socket.socket) -> None:
    clock = FakeClock()
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    q = (1.0, 0.0, 0.0, 0.0)
    with MavlinkSender(out, clock=clock, max_rate_hz=30.0) as sender:
        results = []
        for i in range(50):  # 10 Hz < 30 Hz: all pass
            clock.now = 1000.0 + i * 0.1
            results.append(sender.offer((0.0, 0.0, 0.0), q))
        assert all(results)
        clock.now += 5.0  # a gap: the next pose goes, but no burst after it
        assert sender.offer((0.0, 0.0, 0.0), q)
        clock.now += 0.004
        assert not sender.offer((0.0, 0.0, 0.0), q)
        clock.now += 1.0 / 30.0
        assert sender.offer((0.0, 0.0, 0.0), q)
        for _ in range(52):
            assert receive(autopilot).usec == 0  # no stamp: usec 0 (unknown)


def test_reset_counter_steps_and_wraps(autopilot: socket.socket) -> None:
    clock = FakeClock()
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    q = (1.0, 0.0, 0.0, 0.0)
    seen = []
    with MavlinkSender(out, clock=clock, frame="none") as sender:
        for bumps in (0, 1, 1, 253, 1, 1):
            for _ in range(bumps):
                sender.bump_reset_counter()
            clock.now += 1.0
            assert sender.offer((1.0, 2.0, 3.0), q)
            msg = receive(autopilot)
            assert (msg.x, msg.y, msg.z) == (1.0, 2.0, 3.0)  # frame none
            seen.append(msg.reset_counter)
        assert sender.reset_counter == 1
    assert seen == [0, 1, 2, 255, 0, 1]


def test_configured_covariance_and_no_listener() -> None:
    cov = [0.01 * (i + 1) for i in range(21)]
    with pytest.raises(ValueError, match="21 entries"):
        MavlinkSender("udpout:127.0.0.1:9", covariance=cov[:6])
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nobody listens there now
    with MavlinkSender(f"udpout:127.0.0.1:{port}", covariance=cov) as sender:
        for _ in range(3):
            sender.offer((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))  # never raises
        assert sender.sent + sender.errors + sender.dropped == 3


def test_sender_is_thread_safe(autopilot: socket.socket) -> None:
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    ticks = itertools.count()  # each call one second later: the wall guard never refuses
    stamps = itertools.count(1)
    with MavlinkSender(out, max_rate_hz=1e9, clock=lambda: float(next(ticks))) as sender:
        barrier = threading.Barrier(4)

        def work() -> None:
            barrier.wait(timeout=WAIT_S)
            for _ in range(25):  # stamps 1 µs apart, offered by 4 threads in any order
                sender.offer((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), next(stamps) * 1e-6)

        threads = [threading.Thread(target=work) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(WAIT_S)
        assert sender.sent + sender.dropped + sender.out_of_order == 100 and sender.sent > 0
        msgs = [receive(autopilot) for _ in range(sender.sent)]
    assert len({m.get_seq() for m in msgs}) == len(msgs)  # each got its own sequence number
    usecs = [m.usec for m in msgs]
    assert usecs == sorted(set(usecs))  # strictly increasing in the order they arrived


def test_localhost_reaches_an_ipv4_listener(autopilot: socket.socket) -> None:
    with MavlinkSender(f"udpout:localhost:{autopilot.getsockname()[1]}") as sender:
        assert sender.offer((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))
        assert receive(autopilot).x == 2.0  # ENU y -> NED x


T0 = 1_765_700_000.0
Q0 = (1.0, 0.0, 0.0, 0.0)


def test_rate_limit_runs_on_the_pose_stamps(autopilot: socket.socket) -> None:
    """Stamped poses are decimated on their own clock: the grid is that of the stamps."""
    clock = FakeClock()
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    with MavlinkSender(out, clock=clock, max_rate_hz=25.0) as sender:
        sent = []
        for i in range(101):
            clock.now = 1000.0 + i * 0.01 + 0.003 * (i % 2)  # wall time jitters by 3 ms
            if sender.offer((0.0, 0.0, 0.0), Q0, T0 + i * 0.01):
                sent.append(i)
        assert sent == list(range(0, 101, 4))  # every 40 ms of stamp time: 26 over 1 s
        usecs = [receive(autopilot).usec for _ in sent]
        assert usecs == [round((T0 + i * 0.01) * 1e6) for i in sent]  # rounded, not truncated
        assert sender.stats() == {
            "sent": 26,
            "dropped": 75,
            "out_of_order": 0,
            "clock_resets": 0,
            "heartbeats": sender.heartbeats,
            "errors": 0,
            "reset_counter": 0,
            "max_rate_hz": 25.0,
            "frame": "enu-to-ned",
        }


def test_older_poses_are_dropped_and_the_grid_only_moves_forward(autopilot: socket.socket) -> None:
    clock = FakeClock()
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    with MavlinkSender(out, clock=clock, max_rate_hz=25.0) as sender:  # period 40 ms

        def offer(stamp: float) -> bool:
            clock.now += 0.04  # wall time never limits here
            return sender.offer((0.0, 0.0, 0.0), Q0, stamp)

        assert offer(T0 + 10.0)
        assert not offer(T0 + 9.99)  # older: out of order
        assert not offer(T0 + 10.0)  # the same stamp: not newer
        assert not offer(T0 + 10.0000002)  # newer, but the same usec
        assert not offer(T0 + 10.02)  # newer, before the next slot (10.04): rate
        assert offer(T0 + 10.05)  # slot 10.04 taken; the next is 10.08
        assert not offer(T0 + 9.2)  # 0.85 s older: out of order, the grid does not move
        assert not offer(T0 + 8.5)  # 1.55 s older, alone: a straggler, out of order
        assert not offer(T0 + 10.06)  # still before 10.08
        assert offer(T0 + 10.08)
        usecs = [receive(autopilot).usec for _ in range(3)]
        assert usecs == [round((T0 + s) * 1e6) for s in (10.0, 10.05, 10.08)]
        stats = sender.stats()
        assert (stats["sent"], stats["dropped"], stats["out_of_order"]) == (3, 2, 5)
        assert stats["clock_resets"] == 0


def test_a_reset_clock_restarts_the_grid_once_confirmed(autopilot: socket.socket) -> None:
    clock = FakeClock()
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    with MavlinkSender(out, clock=clock, max_rate_hz=25.0) as sender:

        def offer(stamp: float) -> bool:
            clock.now += 0.04
            return sender.offer((0.0, 0.0, 0.0), Q0, stamp)

        assert offer(T0)
        assert not offer(5.0)  # > 1 s older: a reset or a straggler? Not sent yet.
        assert not offer(4.99)  # older than that one: not confirmed
        assert offer(5.01)  # newer than the last candidate: the clock was reset
        assert not offer(5.02)  # the new grid: next slot 5.05
        assert offer(5.05)
        assert not offer(4.0)  # > 1 s older, alone: a straggler, out of order
        assert not offer(5.06)
        assert offer(5.09)
        usecs = [receive(autopilot).usec for _ in range(4)]
        assert usecs == [round(T0 * 1e6), 5_010_000, 5_050_000, 5_090_000]
        stats = sender.stats()
        assert (stats["clock_resets"], stats["out_of_order"], stats["dropped"]) == (1, 3, 2)
        assert stats["reset_counter"] == 0  # a clock reset is not an estimate reset


def test_wall_clock_guard_limits_a_replay_faster_than_real_time(autopilot: socket.socket) -> None:
    clock = FakeClock()  # frozen: the feed arrives in no time at all
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    with MavlinkSender(out, clock=clock, max_rate_hz=25.0) as sender:
        sent = [i for i in range(101) if sender.offer((0.0, 0.0, 0.0), Q0, T0 + i * 0.01)]
        assert sent == [0, 4]  # two back to back (WALL_BURST), then the wall clock rules
        clock.now += 0.02  # half a period of wall time: half a token
        assert not sender.offer((0.0, 0.0, 0.0), Q0, T0 + 1.01)
        clock.now += 0.02
        assert sender.offer((0.0, 0.0, 0.0), Q0, T0 + 1.02)
        # 4x faster than real time: 100 Hz of stamp time per 25 Hz of wall time.
        sent_at = []
        for i in range(400):
            clock.now += 0.0025
            if sender.offer((0.0, 0.0, 0.0), Q0, T0 + 2.0 + i * 0.01):
                sent_at.append(clock.now)
        assert 24 <= len(sent_at) <= 26  # 1 s of wall time at 25 Hz
        assert most_in_window(sent_at) <= 25 + WALL_BURST
        assert sender.stats()["dropped"] == 99 + 1 + 400 - len(sent_at)
        for _ in range(3 + len(sent_at)):
            receive(autopilot)


@PROPERTY_SETTINGS
@given(
    steps=st.lists(
        st.tuples(
            st.one_of(st.floats(-0.02, 0.05), st.floats(-3.0, 0.5)),  # stamp step [s]
            st.floats(0.0, 0.05),  # wall step [s]
        ),
        min_size=1,
        max_size=60,
    ),
    rate=st.sampled_from([10.0, 30.0, 100.0]),
)
def test_any_input_order_keeps_every_rule(steps: list[tuple[float, float]], rate: float) -> None:
    """Whatever the stamps and the wall clock do, over real UDP: usec strictly increases
    except at a clock reset, and the rate holds on stamp time and on wall time."""
    clock = FakeClock()
    stamp = T0
    sent: list[tuple[float, float]] = []  # (stamp time, wall time) of each message sent
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock,
    ):
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(WAIT_S)
        with MavlinkSender(
            f"udpout:127.0.0.1:{sock.getsockname()[1]}", clock=clock, max_rate_hz=rate
        ) as sender:
            for stamp_step, wall_step in steps:
                stamp += stamp_step
                clock.now += wall_step
                if sender.offer((0.0, 0.0, 0.0), Q0, stamp):
                    sent.append((round(stamp * 1e6) * 1e-6, clock.now))
            usecs = [receive(sock).usec for _ in sent]
    assert sender.sent + sender.dropped + sender.out_of_order == len(steps)
    assert usecs == [round(s * 1e6) for s, _w in sent]
    backwards = [i for i in range(1, len(usecs)) if usecs[i] <= usecs[i - 1]]
    assert len(backwards) == sender.clock_resets
    for i in backwards:  # only where the clock went back by more than CLOCK_RESET_S
        assert usecs[i] < usecs[i - 1] - CLOCK_RESET_S * 1e6
    runs = np.split(np.arange(len(sent)), backwards)
    for run in runs:  # stamp time: one message per slot, so k messages span > (k - 2) periods
        for a, b in itertools.combinations(run, 2):
            assert sent[b][0] - sent[a][0] > (b - a - 1) / rate - 2e-6
    for a, b in itertools.combinations(range(len(sent)), 2):  # wall time: the token bucket
        assert b - a + 1 <= rate * (sent[b][1] - sent[a][1]) + WALL_BURST + 1e-5


# --- real time, real clock ------------------------------------------------------------------


def reordered_feed(kind: str, seconds: float, rng: random.Random) -> list[tuple[float, float]]:
    """``(offer time [s from the start], stamp [s])`` of a 250 Hz feed, in offering order."""
    n = round(seconds * 250.0)
    stamps = [T0 + i * 0.004 for i in range(n)]
    if kind == "shuffled in 12 ms windows":
        order: list[float] = []
        for k in range(0, n, 3):
            window = stamps[k : k + 3]
            rng.shuffle(window)
            order += window
        return [(i * 0.004, s) for i, s in enumerate(order)]
    if kind == "random delays 0-10 ms":
        return sorted((i * 0.004 + rng.uniform(0.0, 0.010), s) for i, s in enumerate(stamps))
    assert kind == "replayed 4x faster"
    return [(i * 0.001, s) for i, s in enumerate(stamps)]


@pytest.mark.parametrize(
    "kind", ["shuffled in 12 ms windows", "random delays 0-10 ms", "replayed 4x faster"]
)
def test_reordered_feed_in_real_time(autopilot: socket.socket, kind: str) -> None:
    """The autopilot's view of a reordered or fast 250 Hz feed at 30 Hz, on the real clock."""
    seconds, rate = 3.0, 30.0
    plan = reordered_feed(kind, seconds, random.Random(kind))
    arrivals = Arrivals(autopilot)
    try:
        with MavlinkSender(
            f"udpout:127.0.0.1:{autopilot.getsockname()[1]}", frame="none"
        ) as sender:
            start = time.monotonic()
            for at, stamp in plan:  # pacing the feed (not waiting for an outcome)
                delay = start + at - time.monotonic()
                if delay > 0.0:
                    time.sleep(delay)
                sender.offer((0.0, 0.0, 0.0), Q0, stamp)
            arrivals.wait_for_poses(sender.sent)
            stats = sender.stats()
    finally:
        arrivals.stop()
    usecs = [msg.usec for _t, msg in arrivals.poses]
    walls = [t for t, _msg in arrivals.poses]
    n = len(usecs)
    assert n == stats["sent"] and stats["clock_resets"] == 0 and stats["errors"] == 0
    assert all(b > a for a, b in itertools.pairwise(usecs))  # never older than one sent
    # Stamp time: exactly the grid's bound (usec is rounded to the microsecond).
    assert n - 1 <= rate * (usecs[-1] - usecs[0]) * 1e-6 + 1e-4
    assert most_in_window([u * 1e-6 for u in usecs]) <= rate + 1
    # Wall time, on arrival (the receiving thread adds its own jitter): the token bucket's bound.
    assert n - 1 <= rate * (walls[-1] - walls[0]) + WALL_BURST
    assert most_in_window(walls) <= rate + WALL_BURST + 1
    assert n >= 0.5 * rate * plan[-1][0]  # and it does send
    if kind != "replayed 4x faster":
        assert sender.out_of_order > 0  # the feed was reordered indeed


def test_heartbeat_at_1_hz_from_open_to_close(autopilot: socket.socket) -> None:
    arrivals = Arrivals(autopilot)
    out = f"udpout:127.0.0.1:{autopilot.getsockname()[1]}"
    try:
        sender = MavlinkSender(out, sysid=7, compid=191)
        opened = time.monotonic()
        try:
            deadline = opened + WAIT_S
            while not arrivals.heartbeats or arrivals.heartbeats[-1][0] < opened + 3.5:
                assert time.monotonic() < deadline, "heartbeats stopped"
                time.sleep(0.05)
            assert sender.offer((0.0, 0.0, 0.0), Q0, T0)  # poses flow in the same sequence
            arrivals.wait_for_poses(1)
        finally:
            sender.close()
        closed = time.monotonic()
        # Nothing after close: wait past two periods, then look.
        while time.monotonic() < closed + 2.0:
            time.sleep(0.05)
    finally:
        arrivals.stop()
    window = [t for t, _msg in arrivals.heartbeats if opened <= t < opened + 3.5]
    assert len(window) in (3, 4), [t - opened for t, _ in arrivals.heartbeats]
    assert arrivals.heartbeats[0][0] - opened < 0.5  # the first one at once
    assert all(t <= closed for t, _msg in arrivals.heartbeats)
    assert arrivals.poses and not arrivals.others
    for _t, msg in arrivals.heartbeats:
        assert msg.get_msgbuf()[0] == 0xFD  # MAVLink 2
        assert (msg.get_srcSystem(), msg.get_srcComponent()) == (7, 191)
        assert msg.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
        assert msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID
        assert msg.system_status == mavlink2.MAV_STATE_ACTIVE
        assert (msg.base_mode, msg.custom_mode, msg.mavlink_version) == (0, 0, 3)
    # One sequence for the component: heartbeats and poses count up together.
    every = sorted(arrivals.heartbeats + arrivals.poses, key=lambda item: item[0])
    seqs = [msg.get_seq() for _t, msg in every]
    assert seqs == [i & 0xFF for i in range(len(seqs))]
    assert sender.stats()["heartbeats"] == len(arrivals.heartbeats)
