"""Subscribers that stop reading never stall the service or the other consumers.

Four processes subscribe to ``status``, to ``homed`` (two) and to ``tracker/**`` and are frozen
with SIGSTOP for 30 s, so their sockets fill up and their links congest, while samples flow
at 1 kHz (each stamped with its send time) and commands change the status several times a
second. A healthy subscriber measures the homed latency (its receive time minus the
sample's stamp) and queries are sent all along. The service runs with its production
default, congestion control DROP on ``homed`` and ``status``: a frozen consumer loses its own
data, nobody else's; nothing the service publishes waits for it.

At the frozen peers' lease expiry (10 s after the freeze) Zenoh closes their links, and
closing a TCP link whose peer does not read blocks the Zenoh receiving thread that does it for
Zenoh's hard-coded 10 s TCP linger (zenoh 1.10.2). Zenoh has 2 such threads by default, so
two frozen peers would stop every raw sample for 10 s; the service gives itself
RX_WORKER_THREADS of them (``ZENOH_RUNTIME``), so the latency bound holds over the whole 30 s,
teardown included, and every query is answered.

The p99 bound depends on the machine, measured on the same stream just before the freeze
and again after the frozen subscribers are gone: on a quiet machine (p99 under QUIET_P99_MS
without frozen subscribers) it is P99_LIMIT_MS; on a machine that other work keeps busy the
scheduler alone delays 1 % of the poses by tens to hundreds of milliseconds, and the bound is
LOADED_P99_LIMIT_MS, which still fails a stall caused by the frozen consumers: a stream that
waits for them stops until the lease (BLOCK) or falls behind by a millisecond per pose.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt
import orjson
import pytest
import zenoh

from support.processes import LoggedProcess
from support.service import ServiceProcess
from support.sessions import get_json, is_matching, open_session, wait_until
from tracker_homing.io.zenoh_config import RX_WORKER_THREADS, ZENOH_RUNTIME

FloatArray = npt.NDArray[np.float64]
STALL_S = 30.0
LEASE_S = 10.0  # Zenoh's default lease: a frozen peer's link is closed after it
RATE_HZ = 1000.0
P99_LIMIT_MS = 10.0
QUIET_P99_MS = 3.0
LOADED_P99_LIMIT_MS = 500.0
BASELINE_S = 3.0  # the stream's own latency before the freeze and after the frozen are gone
QUERY_TIMEOUT_S = 5.0
COMMAND_PERIOD_S = 0.1
KEYS = ("tracker/vive1/status", "tracker/vive1/homed", "tracker/vive1/homed", "tracker/**")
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
    after_lease = latencies[times >= LEASE_S]
    p50, p99, worst = np.percentile(latencies, [50, 99, 100])
    lease_p99, lease_worst = np.percentile(after_lease, [99, 100])
    print(
        f"\n{len(latencies)} homed poses in {STALL_S:g} s with {len(KEYS)} frozen subscribers:"
        f" latency p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {worst:.1f} ms; after their lease expiry"
        f" ({LEASE_S:g} s, Zenoh's link teardown): p99 {lease_p99:.2f} ms, max"
        f" {lease_worst:.1f} ms; {answered} queries answered, {len(load.unanswered)}"
        f" unanswered; without frozen subscribers (before and after): p99"
        f" {baseline_p99:.2f} ms (limit {limit:.1f} ms)"
    )
    assert not load.unanswered, load.unanswered
    assert answered > STALL_S, answered  # commands kept changing the status
    assert len(before_lease) > 0.8 * RATE_HZ * LEASE_S, len(before_lease)
    assert len(after_lease) > 0.8 * RATE_HZ * (STALL_S - LEASE_S), len(after_lease)
    assert p99 < limit, (p50, p99, worst, baseline_p99)


def _rx_threads(pid: int) -> int:
    """Zenoh's receiving threads (``rx-0``, ``rx-1``, …) of process ``pid``."""
    names = [(task / "comm").read_text().strip() for task in Path(f"/proc/{pid}/task").iterdir()]
    return sum(1 for name in names if re.fullmatch(r"rx-\d+", name))


@pytest.mark.parametrize(
    ("environment", "expected"),
    [({}, RX_WORKER_THREADS), ({ZENOH_RUNTIME: "(rx: (worker_threads: 3))"}, 3)],
    ids=["service default", "the user's ZENOH_RUNTIME"],
)
def test_the_service_has_enough_receiving_threads_unless_the_user_says(
    tmp_path: Path, environment: dict[str, str], expected: int
) -> None:
    """Zenoh starts its receiving threads with the first link: count them once a client
    is connected. A ZENOH_RUNTIME of the user is never replaced."""
    service = ServiceProcess(tmp_path, env=environment)
    with _without_runtime_variable(), service, open_session("client", connect=[service.endpoint]):
        assert service.proc is not None
        pid = service.proc.pid
        wait_until(lambda: _rx_threads(pid) == expected or None, 10.0, 0.05, "rx threads")
        line = service.wait_for_log("ZENOH_RUNTIME")
    assert f"worker_threads: {expected}" in line, line


@contextlib.contextmanager
def _without_runtime_variable() -> Iterator[None]:
    saved = os.environ.pop(ZENOH_RUNTIME, None)
    try:
        yield
    finally:
        if saved is not None:
            os.environ[ZENOH_RUNTIME] = saved


def test_a_subscriber_on_the_same_host_over_a_unix_socket(tmp_path: Path) -> None:
    """``unixsock-stream`` links have no TCP linger: the same-host listener of the README."""
    socket_path = tmp_path / "zenoh.sock"
    endpoint = f"unixsock-stream/{socket_path}"
    service = ServiceProcess(tmp_path, ["--listen", endpoint], listen=False)
    with service, open_session("client", connect=[endpoint]) as session:
        homed: list[dict[str, object]] = []
        session.declare_subscriber(
            "tracker/vive1/homed", lambda s: homed.append(orjson.loads(s.payload.to_bytes()))
        )
        raw = session.declare_publisher("tracker/vive1/raw")
        wait_until(lambda: is_matching(raw) or None, 10.0, 0.05, "the service's subscriber")
        for seq in range(5):
            raw.put(_stamped(seq))
        wait_until(lambda: len(homed) >= 5 or None, 10.0, 0.05, "five homed poses")
        assert service.stop() == 0
    assert [pose["seq"] for pose in homed] == [0, 1, 2, 3, 4]
    assert "listening on " + endpoint in "\n".join(service.lines)
