"""What the autopilot sees from :class:`MavlinkSender` on reordered and replayed feeds.

A 250 Hz feed of stamped poses is offered in real time (``--seconds``) to a
sender at 30 Hz; a UDP socket on 127.0.0.1 receives the messages as an
autopilot would (pymavlink) and records their arrival time. Feeds:

- ``in order``: stamps in order;
- ``shuffled 12 ms``: stamps shuffled within windows of 3 samples (12 ms);
- ``random 0-10 ms``: each pose delayed by a uniform 0..10 ms, offered in arrival order;
- ``replay x4``: stamps in order, offered four times faster than real time.

It prints, per feed, the messages received, the rate on stamp time
((n - 1) / stamp span) and on wall time ((n - 1) / arrival span), the most
messages in any 1 s window of each, the ``usec`` regressions (a message whose
``usec`` is not above the previous one's) and the HEARTBEATs received. A
figure, not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import random
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from tracker_homing.io.mavlink_udp import MavlinkSender

INPUT_HZ = 250.0
DT = 1.0 / INPUT_HZ
T0 = 1_765_700_000.0
IDENTITY = (1.0, 0.0, 0.0, 0.0)


@dataclass
class Autopilot:
    """Receives on a free port of 127.0.0.1 in a thread; records (arrival, usec) per pose."""

    sock: socket.socket = field(default_factory=lambda: socket.socket(type=socket.SOCK_DGRAM))
    poses: list[tuple[float, int]] = field(default_factory=list)
    heartbeats: list[float] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    @property
    def endpoint(self) -> str:
        return f"udpout:127.0.0.1:{self.sock.getsockname()[1]}"

    def _run(self) -> None:
        parser = mavlink2.MAVLink(None)
        while not self.stop.is_set():
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            now = time.monotonic()
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT":
                    self.heartbeats.append(now)
                elif msg.get_type() == "VISION_POSITION_ESTIMATE":
                    self.poses.append((now, int(msg.usec)))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(1.0)
        self.sock.close()


def schedule(feed: str, n: int, rng: random.Random) -> list[tuple[float, float]]:
    """``(offer time [s from start], stamp [s])`` of each pose, in the order offered."""
    stamps = [T0 + i * DT for i in range(n)]
    if feed == "in order":
        return [(i * DT, s) for i, s in enumerate(stamps)]
    if feed == "shuffled 12 ms":
        order: list[float] = []
        for k in range(0, n, 3):
            window = stamps[k : k + 3]
            rng.shuffle(window)
            order += window
        return [(i * DT, s) for i, s in enumerate(order)]
    if feed == "random 0-10 ms":
        return sorted((i * DT + rng.uniform(0.0, 0.010), s) for i, s in enumerate(stamps))
    if feed == "replay x4":
        return [(i * DT / 4.0, s) for i, s in enumerate(stamps)]
    raise ValueError(feed)


def most_in_window(times: np.ndarray, window_s: float = 1.0) -> int:
    """The most values of sorted ``times`` in any half-open window of ``window_s``."""
    ends = np.searchsorted(times, times + window_s, side="left")
    return int(np.max(ends - np.arange(len(times)))) if len(times) else 0


def run(feed: str, seconds: float, rate_hz: float, seed: int) -> str:
    rng = random.Random(seed)
    autopilot = Autopilot()
    plan = schedule(feed, round(seconds * INPUT_HZ), rng)
    sender = MavlinkSender(autopilot.endpoint, max_rate_hz=rate_hz, frame="none")
    start = time.monotonic()
    for at, stamp in plan:
        delay = start + at - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        sender.offer((0.0, 0.0, 0.0), IDENTITY, stamp)
    end = time.monotonic()
    sender.close()
    time.sleep(0.2)  # let the last datagrams arrive
    autopilot.close()
    arrival = np.array([a for a, _ in autopilot.poses])
    usec = np.array([u for _, u in autopilot.poses], dtype=np.int64)
    n = len(usec)
    stamp_span = (usec.max() - usec.min()) * 1e-6 if n > 1 else float("nan")
    wall_span = arrival[-1] - arrival[0] if n > 1 else float("nan")
    regressions = int(np.count_nonzero(np.diff(usec) <= 0))
    beats = sum(start <= t <= end for t in autopilot.heartbeats)
    return (
        f"{feed:<16} {n:5d} msgs  stamp {(n - 1) / stamp_span:6.1f} Hz "
        f"(max {most_in_window(np.sort(usec) * 1e-6):3d}/s)  "
        f"wall {(n - 1) / wall_span:6.1f} Hz (max {most_in_window(arrival):3d}/s)  "
        f"usec regressions {regressions:4d}  heartbeats {beats} in {end - start:.2f} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="real time per feed")
    parser.add_argument("--rate", type=float, default=30.0, help="the sender's limit [Hz]")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    print(f"250 Hz of stamps offered to a {args.rate:g} Hz MavlinkSender, {args.seconds:g} s each")
    for feed in ("in order", "shuffled 12 ms", "random 0-10 ms", "replay x4"):
        print(run(feed, args.seconds, args.rate, args.seed))


if __name__ == "__main__":
    main()
