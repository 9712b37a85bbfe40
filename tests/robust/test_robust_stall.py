"""Subscribers that stop reading never stall the service or the other consumers.

Three processes subscribe to ``status``, to ``homed`` and to ``tracker/**`` and are frozen
with SIGSTOP for 30 s, so their sockets fill up and their links congest, while samples flow
at 1 kHz (each stamped with its send time) and commands change the status several times a
second. A healthy subscriber measures the homed latency (its receive time minus the
sample's stamp) and queries are sent all along. The service runs with its production
default, congestion control DROP on ``homed`` and ``status``: a frozen consumer loses its own
data, nobody else's; nothing the service publishes waits for it.

What Zenoh itself does at the frozen peers' lease expiry (10 s after the freeze) is outside
the service: it closes their links, and closing a TCP link whose peer does not read blocks
Zenoh's forwarding for its hard-coded 10 s TCP linger, in zenohd just as in a peer
(eclipse-zenoh/zenoh#2718 and #1101, zenoh 1.10.2, the latest). So the latency bound is
checked until the first lease can expire (``LEASE_S``); over the whole 30 s every query is
answered (its timeout outlasts the linger) and the figures are printed.

The p99 bound depends on the machine, measured on the same stream just before the freeze
and again after the frozen subscribers are gone: on a quiet machine (p99 under QUIET_P99_MS
without frozen subscribers) it is P99_LIMIT_MS; on a machine that other work keeps busy the
scheduler alone delays 1 % of the poses by tens to hundreds of milliseconds, and the bound is
LOADED_P99_LIMIT_MS, which still fails a stall caused by the frozen consumers: a stream that
waits for them stops until the lease (BLOCK) or falls behind by a millisecond per pose.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt
import orjson
import zenoh

from support.processes import LoggedProcess
from support.service import ServiceProcess
from support.sessions import get_json, open_session, wait_until

FloatArray = npt.NDArray[np.float64]
STALL_S = 30.0
LEASE_S = 9.0  # Zenoh's default lease is 10 s: a frozen peer's link is closed after it
RATE_HZ = 1000.0
P99_LIMIT_MS = 10.0
QUIET_P99_MS = 3.0
LOADED_P99_LIMIT_MS = 500.0
BASELINE_S = 3.0  # the stream's own latency before the freeze and after the frozen are gone
QUERY_TIMEOUT_S = 15.0  # outlasts Zenoh's 10 s linger stall
COMMAND_PERIOD_S = 0.1
KEYS = ("tracker/vive1/status", "tracker/vive1/homed", "tracker/**")
SUBSCRIBER = (
    "import sys, time, zenoh\n"
    "c = zenoh.Config()\n"
    "c.insert_json5('mode', '\"client\"')\n"
    "c.insert_json5('scouting/multicast/enabled', 'false')\n"
    "c.insert_json5('connect/endpoints', '[\"' + sys.argv[1] + '\"]')\n"
    "with zenoh.open(c) as s:\n"
    "    s.declare_subscriber(sys.argv[2], lambda sample: None)\n"
    "    print('subscribed', sys.argv[2], file=sys.stderr, flush=True)\n"
    "    while True:\n"
    "        time.sleep(1)\n"
)


def _stamped(seq: int) -> bytes:
    return orjson.dumps(
        {
            "position": {"x": 0.1, "y": 0.2, "z": 0.3},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "stamp": time.time(),
            "seq": seq,
        }
    )


class Load:
    """The healthy side: a 1 kHz stamped stream, a latency-measuring subscriber, and a
    thread of commands and status queries that counts unanswered ones."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.arrivals: list[tuple[float, float]] = []  # (monotonic time [s], latency [ms])
        self.unanswered: list[str] = []
        self.answered = 0
        self._stop = threading.Event()
        self._sub = session.declare_subscriber("tracker/vive1/homed", self._on_homed)
        self._raw = session.declare_publisher(
            "tracker/vive1/raw", congestion_control=zenoh.CongestionControl.DROP
        )
        self._threads = [
            threading.Thread(target=f, daemon=True) for f in (self._stream, self._commands)
        ]
        for thread in self._threads:
            thread.start()

    def _on_homed(self, sample: zenoh.Sample) -> None:
        sent = orjson.loads(sample.payload.to_bytes())["stamp"]
        self.arrivals.append((time.monotonic(), (time.time() - sent) * 1e3))

    def _stream(self) -> None:
        seq, next_at = 0, time.monotonic()
        while not self._stop.is_set():
            self._raw.put(_stamped(seq))
            seq += 1
            next_at += 1.0 / RATE_HZ
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # pacing the stream, not synchronising the test
            elif delay < -0.1:
                next_at = time.monotonic()

    def _commands(self) -> None:
        """Status changes several times a second; every query must be answered."""
        names = ["cmd/zero?samples=5", "cmd/reset", "status"]
        i = 0
        while not self._stop.is_set():
            name = names[i % len(names)]
            if get_json(self.session, f"tracker/vive1/{name}", timeout_s=QUERY_TIMEOUT_S):
                self.answered += 1
            else:
                self.unanswered.append(name)
            i += 1
            self._stop.wait(COMMAND_PERIOD_S)  # pacing: a few status changes a second

    def measure(self, seconds: float, during: Callable[[], None]) -> tuple[FloatArray, int]:
        """``(seconds since during(), latency [ms])`` of each pose over ``seconds`` after
        ``during()``, and the queries answered meanwhile."""
        during()
        began, start, answered = time.monotonic(), len(self.arrivals), self.answered
        self._stop.wait(seconds)  # the duration of the stall is the point of the test
        arrivals = np.array(self.arrivals[start:], dtype=np.float64).reshape(-1, 2)
        arrivals[:, 0] -= began
        return arrivals, self.answered - answered

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(10.0)
        self._raw.undeclare()
        self._sub.undeclare()


def _thaw_and_kill(frozen: list[LoggedProcess]) -> None:
    while frozen:
        proc = frozen.pop()
        proc.proc.send_signal(signal.SIGCONT)
        proc.stop(signal.SIGKILL)


def test_frozen_subscribers_stall_nobody_else(tmp_path: Path) -> None:
    service = ServiceProcess(
        tmp_path, ["--homed-congestion", "drop", "--avg-samples", "5", "--loss-timeout-s", "2"]
    )
    with service, open_session("client", connect=[service.endpoint]) as session:
        load = Load(session)
        frozen: list[LoggedProcess] = []
        try:
            wait_until(lambda: len(load.arrivals) > 500 or None, 20.0, 0.05, "the stream")
            for key in KEYS:
                proc = LoggedProcess([sys.executable, "-c", SUBSCRIBER, service.endpoint, key])
                proc.wait_for_log("subscribed", 20.0)
                frozen.append(proc)

            def freeze() -> None:
                for proc in frozen:
                    proc.proc.send_signal(signal.SIGSTOP)

            before, _ = load.measure(BASELINE_S, lambda: None)
            arrivals, answered = load.measure(STALL_S, freeze)
            _thaw_and_kill(frozen)
            after, _ = load.measure(BASELINE_S, lambda: None)
        finally:
            load.close()
            _thaw_and_kill(frozen)
        assert service.stop() == 0
    times, latencies = arrivals[:, 0], arrivals[:, 1]
    baseline_p99 = float(max(np.percentile(before[:, 1], 99), np.percentile(after[:, 1], 99)))
    limit = P99_LIMIT_MS if baseline_p99 < QUIET_P99_MS else LOADED_P99_LIMIT_MS
    before_lease = latencies[times < LEASE_S]
    p50, p99, worst = np.percentile(before_lease, [50, 99, 100])
    all_p50, all_p99, all_worst = np.percentile(latencies, [50, 99, 100])
    print(
        f"\n{len(latencies)} homed poses in {STALL_S:g} s with 3 frozen subscribers; until the"
        f" first lease expiry ({LEASE_S:g} s): latency p50 {p50:.2f} ms, p99 {p99:.2f} ms, max"
        f" {worst:.1f} ms; over the whole {STALL_S:g} s (Zenoh's link teardown included): p50"
        f" {all_p50:.2f} ms, p99 {all_p99:.2f} ms, max {all_worst:.0f} ms; {answered} queries"
        f" answered, {len(load.unanswered)} unanswered; without frozen subscribers (before"
        f" and after): p99 {baseline_p99:.2f} ms (limit {limit:.1f} ms)"
    )
    assert not load.unanswered, load.unanswered
    assert answered > STALL_S, answered  # commands kept changing the status
    assert len(before_lease) > 0.8 * RATE_HZ * LEASE_S, len(before_lease)
    assert p99 < limit, (p50, p99, worst, baseline_p99)
