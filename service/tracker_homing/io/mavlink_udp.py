"""UDP adapters for MAVLink: a receiver thread (``udpin:``) and a rate-limited sender (``udpout:``)
that also sends the component's 1 Hz ``HEARTBEAT``.

Plain ``socket`` UDP rather than ``pymavlink.mavutil``: mavutil keeps process-wide
state (``os.environ`` ``MAVLINK_DIALECT``/``MAVLINK20``, a module-level dialect),
has no clean way to stop a blocking reader from another thread, and would hide
the per-datagram errors we count. All MAVLink messages are still packed and decoded
by pymavlink (:mod:`tracker_homing.wire.mavlink_codec`).

- ``udpin:HOST:PORT`` binds HOST:PORT (``0.0.0.0`` for all interfaces, port 0 for
  any free port) and accepts datagrams from any sender, MAVLink 1 and 2 mixed.
- ``udpout:HOST:PORT`` sends to HOST:PORT.

Sender → tracker id: ``SYSID:COMPID=ID`` strings (COMPID may be ``*``). With no
mapping every sender, and every undecodable datagram, belongs to the single
default tracker; with a mapping, senders not in it are rejected as
``unknown_sender`` and undecodable datagrams are reported with tracker None.
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping

from ..contract.keys import check_tracker_id
from ..core.pacing import OutputPacer
from ..core.rotations import Quat, Vec3
from ..wire.mavlink_codec import (
    DEFAULT_COMPID,
    DEFAULT_SYSID,
    Convention,
    DecodedPose,
    MavlinkDecoder,
    OutFrame,
    Rejection,
    check_out_frame,
    encode_heartbeat,
    encode_vision_position_estimate,
)

log = logging.getLogger(__name__)

UNKNOWN_SENDER = "unknown_sender"
DEFAULT_OUT_RATE_HZ = 30.0
HEARTBEAT_PERIOD_S = 1.0
_UINT64_MAX = 2**64 - 1

_MAX_DATAGRAM = 65_535
_RCVBUF_BYTES = 1 << 20  # ask for 1 MiB (the kernel caps it at net.core.rmem_max)
_POLL_S = 0.1  # the receiver thread checks its stop flag this often (stop joins well within 1 s)

TrackerMap = Mapping[tuple[int, int | None], str]
OnPose = Callable[[str, Vec3, Quat, float], None]
OnReject = Callable[[str | None, str], None]


def parse_endpoint(text: str, scheme: str) -> tuple[str, int]:
    """``(host, port)`` of ``'<scheme>:HOST:PORT'`` (IPv6 hosts in brackets); ValueError otherwise.

    ``scheme`` is ``udpin`` (port 0 allowed: any free port) or ``udpout``.
    """
    example = "udpin:0.0.0.0:14550" if scheme == "udpin" else "udpout:127.0.0.1:14550"
    head, sep, rest = text.partition(":")
    host, sep2, port_text = rest.rpartition(":")
    if head != scheme or not sep or not sep2 or not host or not port_text:
        raise ValueError(
            f"invalid MAVLink endpoint {text!r}: expected {scheme}:HOST:PORT, e.g. {example}"
        )
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    low = 0 if scheme == "udpin" else 1
    if not (port_text.isascii() and port_text.isdigit()) or not low <= int(port_text) <= 65535:
        raise ValueError(f"invalid port in MAVLink endpoint {text!r}: use {low}..65535")
    return host, int(port_text)


def parse_tracker_map(specs: Iterable[str]) -> dict[tuple[int, int | None], str]:
    """``{(sysid, compid or None for '*'): tracker_id}`` from ``SYSID:COMPID=ID`` strings."""
    result: dict[tuple[int, int | None], str] = {}
    for spec in specs:
        bad = f"invalid MAVLink tracker mapping {spec!r}"
        ids, eq, tracker = spec.partition("=")
        sysid_text, colon, compid_text = ids.partition(":")
        if not eq or not colon:
            raise ValueError(f"{bad}: expected SYSID:COMPID=ID, e.g. 1:197=vive1")
        try:
            sysid = int(sysid_text)
            compid = None if compid_text.strip() == "*" else int(compid_text)
        except ValueError:
            raise ValueError(f"{bad}: SYSID and COMPID are integers (COMPID may be *)") from None
        if not 0 <= sysid <= 255 or (compid is not None and not 0 <= compid <= 255):
            raise ValueError(f"{bad}: SYSID and COMPID are 0..255")
        key = (sysid, compid)
        if key in result:
            raise ValueError(f"duplicate MAVLink tracker mapping for {ids!r}")
        result[key] = check_tracker_id(tracker.strip())
    return result


def _resolve(host: str, port: int, passive: bool) -> tuple[int, tuple[str, int]]:
    """``(address family, sockaddr)`` of a UDP endpoint; ValueError when it does not resolve."""
    flags = socket.AI_PASSIVE if passive else 0
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM, flags=flags)
    except socket.gaierror as exc:
        raise ValueError(f"cannot resolve MAVLink host {host!r}: {exc}") from exc
    # IPv4 first: "localhost" often resolves to ::1 first, which an IPv4 peer never sees.
    infos.sort(key=lambda info: info[0] != socket.AF_INET)
    family, _type, _proto, _name, sockaddr = infos[0]
    return family, (str(sockaddr[0]), int(sockaddr[1]))


def check_udpin(endpoint: str) -> None:
    """ValueError (one sentence) unless ``udpin:HOST:PORT`` parses, resolves and can be bound
    now (the probe socket is closed again at once)."""
    host, port = parse_endpoint(endpoint, "udpin")
    family, sockaddr = _resolve(host, port, passive=True)
    with socket.socket(family, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind(sockaddr)
        except OSError as exc:
            raise ValueError(f"cannot listen on {endpoint!r}: {exc.strerror or exc}") from None


def check_udpout(endpoint: str) -> None:
    """ValueError (one sentence) unless ``udpout:HOST:PORT`` parses and resolves."""
    host, port = parse_endpoint(endpoint, "udpout")
    _resolve(host, port, passive=False)


def open_udpout(endpoint: str) -> tuple[socket.socket, tuple[str, int]]:
    """An unbound UDP socket and the resolved address of ``udpout:HOST:PORT``; ValueError."""
    host, port = parse_endpoint(endpoint, "udpout")
    family, addr = _resolve(host, port, passive=False)
    return socket.socket(family, socket.SOCK_DGRAM), addr


class MavlinkReceiver:
    """Receives ``VISION_POSITION_ESTIMATE`` on ``udpin:HOST:PORT`` in a background thread.

    Calls ``on_pose(tracker_id, p_b [m], q_b,tr (w, x, y, z), stamp_s)`` per accepted
    message and ``on_reject(tracker_id | None, reason)`` per dropped one, from the
    receiver thread: keep callbacks short (enqueue). ``stamp_s`` is the message's
    ``usec`` / 1e6, or ``clock()`` at receipt when ``usec`` is 0. A callback that
    raises is logged and the thread carries on. The socket is bound on
    construction (``address`` gives the bound port); ``start``/``stop`` or ``with``.
    """

    def __init__(
        self,
        endpoint: str,
        on_pose: OnPose,
        on_reject: OnReject,
        *,
        convention: Convention = "rexygen",
        default_tracker: str = "vive1",
        tracker_map: TrackerMap | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        host, port = parse_endpoint(endpoint, "udpin")
        family, sockaddr = _resolve(host, port, passive=True)
        self._decoder = MavlinkDecoder(convention)
        self._on_pose = on_pose
        self._on_reject = on_reject
        self._default = check_tracker_id(default_tracker)
        self._map: dict[tuple[int, int | None], str] = dict(tracker_map or {})
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            with contextlib.suppress(OSError):
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
            self._sock.bind(sockaddr)
        except OSError as exc:
            self._sock.close()
            raise ValueError(f"cannot listen on {endpoint!r}: {exc}") from exc
        self._sock.settimeout(_POLL_S)
        self.datagrams = 0

    @property
    def address(self) -> tuple[str, int]:
        """The bound ``(host, port)``."""
        name = self._sock.getsockname()
        return str(name[0]), int(name[1])

    @property
    def counts(self) -> Counter[str]:
        """Rejections so far by reason (the decoder's totals; ``unknown_sender`` not included)."""
        return self._decoder.counts

    def start(self) -> None:
        """Start the receiver thread (once)."""
        if self._thread is not None:
            raise RuntimeError("MavlinkReceiver already started")
        self._thread = threading.Thread(target=self._run, name="mavlink-in", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        """Stop the thread (joined within ``timeout`` s) and close the socket. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._sock.close()

    def __enter__(self) -> MavlinkReceiver:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _tracker(self, sysid: int | None, compid: int | None) -> str | None:
        if not self._map:
            return self._default
        if sysid is None or compid is None:
            return None
        return self._map.get((sysid, compid)) or self._map.get((sysid, None))

    def _run(self) -> None:
        sock = self._sock
        while not self._stop.is_set():
            try:
                datagram = sock.recv(_MAX_DATAGRAM)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                log.exception("MAVLink receive failed")
                continue
            self.datagrams += 1
            for item in self._decoder.feed(datagram):
                try:
                    self._deliver(item)
                except Exception:
                    log.exception("MAVLink callback raised")

    def _deliver(self, item: DecodedPose | Rejection) -> None:
        if isinstance(item, Rejection):
            self._on_reject(self._tracker(item.sysid, item.compid), item.reason)
            return
        tracker = self._tracker(item.sysid, item.compid)
        if tracker is None:
            self._on_reject(None, UNKNOWN_SENDER)
            return
        stamp = item.usec * 1e-6 if item.usec else self._clock()
        self._on_pose(tracker, item.position, item.orientation, stamp)


class MavlinkSender:
    """Sends homed poses to ``udpout:HOST:PORT`` as standard ``VISION_POSITION_ESTIMATE``,
    and a 1 Hz ``HEARTBEAT`` while open.

    ``offer`` is called for every pose; what goes out follows the pacing rules of
    :class:`~tracker_homing.core.pacing.OutputPacer` (newest only, rate on stamp time, rate on
    wall time).

    Dropped poses are never queued: every message sent is the pose offered at
    that moment. ``stamp_s`` is the sensor's time (seconds); a pose offered
    without one uses ``clock()`` as its stamp time and sends ``usec`` 0 (use one
    or the other). ``usec`` = round(stamp_s * 1e6). ``reset_counter`` (0..255,
    wraps) is sent in every message; call ``bump_reset_counter`` when homing or
    zeroing changes.

    The ``HEARTBEAT`` (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
    MAV_STATE_ACTIVE, the same sysid/compid and sequence numbers as the poses)
    goes out from a background thread once per second from construction until
    ``close``, whether poses flow or not. Thread-safe.
    """

    def __init__(
        self,
        endpoint: str,
        *,
        frame: OutFrame = "enu-to-ned",
        max_rate_hz: float = DEFAULT_OUT_RATE_HZ,
        covariance: list[float] | None = None,
        sysid: int = DEFAULT_SYSID,
        compid: int = DEFAULT_COMPID,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        parse_endpoint(endpoint, "udpout")
        if not (math.isfinite(max_rate_hz) and max_rate_hz > 0.0):
            raise ValueError(f"MAVLink output rate must be > 0 Hz, got {max_rate_hz!r}")
        self._pacer = OutputPacer(max_rate_hz, clock())
        if covariance is not None and len(covariance) != 21:
            raise ValueError(f"MAVLink covariance needs 21 entries, got {len(covariance)}")
        self.frame = check_out_frame(frame)
        self._covariance = covariance
        self._sysid = sysid
        self._compid = compid
        self._clock = clock
        self._lock = threading.Lock()
        self._seq = 0
        self._reset_counter = 0
        self.sent = 0
        self.heartbeats = 0
        self.errors = 0
        self._sock, self._addr = open_udpout(endpoint)
        self._closing = threading.Event()
        self._heartbeat = threading.Thread(target=self._beat, name="mavlink-heartbeat", daemon=True)
        self._heartbeat.start()

    @property
    def dropped(self) -> int:
        """Poses refused by the rate rules."""
        return self._pacer.dropped

    @property
    def out_of_order(self) -> int:
        """Poses refused for being older than the last one sent."""
        return self._pacer.out_of_order

    @property
    def clock_resets(self) -> int:
        """Resets of the sender's clock seen."""
        return self._pacer.clock_resets

    @property
    def reset_counter(self) -> int:
        """The reset_counter sent now (0..255)."""
        return self._reset_counter

    def bump_reset_counter(self) -> int:
        """Step reset_counter (mod 256) when homing or zeroing changes; returns the new value."""
        with self._lock:
            self._reset_counter = (self._reset_counter + 1) & 0xFF
            return self._reset_counter

    def offer(self, position_m: Vec3, quat: Quat, stamp_s: float | None = None) -> bool:
        """Send p_c [m], q_c,tr (w, x, y, z) if the rules allow; True when sent.

        ``stamp_s`` (seconds) becomes ``usec`` (rounded to the microsecond); None,
        non-finite or negative sends 0 (unknown) and the pose's time is
        ``clock()``. A pose that cannot be encoded or sent is counted in
        ``errors``, never raised.
        """
        stamped = stamp_s is not None and math.isfinite(stamp_s) and stamp_s > 0.0
        with self._lock:
            wall = self._clock()
            if stamped and stamp_s is not None:
                usec = min(round(stamp_s * 1e6), _UINT64_MAX)
                t = usec * 1e-6
            else:
                usec, t = 0, wall
            if not self._pacer.admit(usec if stamped else None, t, wall):
                return False
            try:
                frame = encode_vision_position_estimate(
                    position_m,
                    quat,
                    usec,
                    self._reset_counter,
                    self._covariance,
                    self.frame,
                    sysid=self._sysid,
                    compid=self._compid,
                    seq=self._seq,
                )
                self._sock.sendto(frame, self._addr)
            except (ValueError, OSError) as exc:
                self.errors += 1
                log.debug("MAVLink send failed: %s", exc)
                return False
            self._seq = (self._seq + 1) & 0xFF
            self.sent += 1
            return True

    def _beat(self) -> None:
        """The heartbeat thread: one HEARTBEAT now and every HEARTBEAT_PERIOD_S until close."""
        due = time.monotonic()
        while not self._closing.is_set():
            with self._lock:
                try:
                    beat = encode_heartbeat(sysid=self._sysid, compid=self._compid, seq=self._seq)
                    self._sock.sendto(beat, self._addr)
                    self._seq = (self._seq + 1) & 0xFF
                    self.heartbeats += 1
                except OSError as exc:
                    self.errors += 1
                    log.debug("MAVLink heartbeat failed: %s", exc)
            # Late (a stalled process): the next one goes at once, never a burst.
            due = max(due + HEARTBEAT_PERIOD_S, time.monotonic())
            self._closing.wait(due - time.monotonic())

    def stats(self) -> dict[str, int | float | str]:
        """Counters for ``status``: sent, dropped (rate), out_of_order, clock_resets,
        heartbeats, errors, reset_counter, rate, frame."""
        with self._lock:
            return {
                "sent": self.sent,
                "dropped": self.dropped,
                "out_of_order": self.out_of_order,
                "clock_resets": self.clock_resets,
                "heartbeats": self.heartbeats,
                "errors": self.errors,
                "reset_counter": self._reset_counter,
                "max_rate_hz": self._pacer.rate_hz,
                "frame": self.frame,
            }

    def close(self) -> None:
        """Stop the heartbeat (joined within 1 s) and close the socket. Idempotent."""
        self._closing.set()
        self._heartbeat.join(timeout=1.0)
        with self._lock:
            self._sock.close()

    def __enter__(self) -> MavlinkSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
