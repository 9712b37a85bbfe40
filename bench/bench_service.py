"""The service against a bare Zenoh relay (``make bench``): throughput, latency, CPU, memory.

Three processes on loopback, each its own Python interpreter:

- a **publisher** (Zenoh client) that puts raw samples on ``tracker/{id}/raw``;
- the **hub** under test, a Zenoh peer listening on a free port: either a bare
  relay (a subscriber per tracker that republishes each raw payload unchanged on
  ``tracker/{id}/homed``) or ``tracker-homing serve --homed-congestion block``,
  homed and zeroed so that every pose goes through R_bc, P1 and the zero offset;
- a **receiver** (Zenoh client) subscribed to ``tracker/*/homed``.

Every publisher uses congestion control BLOCK, so nothing is dropped silently;
each sample carries a unique ``seq``, the publisher keeps the CLOCK_MONOTONIC
time of each ``put`` (system-wide on Linux) and the receiver the arrival time of
each ``seq``: latency is arrival minus put, and every ``seq`` sent is accounted
for (sent / received / lost / duplicates). The relay and the service run
alternately, case by case, with the same publisher and receiver code.

- throughput: the publisher floods (BLOCK back-pressure paces it); rate is
  (received - 1) / (last arrival - first arrival);
- latency: the publisher is paced (1 kHz for 1 tracker, 10 x 1 kHz for 10) so
  that queueing does not dominate;
- sustained: the service alone, 10 trackers x 1 kHz for ``--sustained-s``, no
  loss allowed and resident memory flat (start of the stream vs its end).

CPU time per sample of the hub comes from /proc/PID/stat (utime + stime) before
and after each case; resident memory from /proc/PID/status (VmRSS). A figure,
not a test: the targets are printed as PASS/MISS and the exit status is 0.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib.util
import itertools
import json
import os
import platform
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt
import zenoh

from bench_core import cpu_model, homed_and_zeroed_tracker, random_quat
from tracker_homing.contract.calibration import Calibration
from tracker_homing.io.calibration_store import save_calibration

PREFIX = "tracker"
BODIES = 4096  # distinct poses cycled through by the publisher
WARMUP_PERIOD_S = 0.005
IDLE_TIMEOUT_S = 5.0  # the receiver gives up this long after the last arrival
READY_TIMEOUT_S = 30.0
SUSTAINED_RATE_HZ = 1000.0
SUSTAINED_TRACKERS = 10
RSS_FLAT_MB = 10.0
THROUGHPUT_RATIO = 0.8  # issue 23's targets, for the native kernel
MEDIAN_ADDED_US = 30.0
P99_ADDED_US = 200.0
SCRIPT = Path(__file__).resolve()
ROS2_HUB = "service --ros2"
SPLIT_HUB = "service, timed"  # serve in the bench's process, with clocks around its parts
PYTHON_HUB = "service, python kernel"  # "service" is the native kernel when it is installed
NATIVE_INSTALLED = importlib.util.find_spec("tracker_homing_native") is not None
KERNEL_ENV = "TRACKER_HOMING_KERNEL"
ROS2_KEYS = ("0/tracker_homing/*/pose/**", "0/tf/**")  # the data keys of pose and /tf
Int64Array = npt.NDArray[np.int64]


# ----------------------------------------------------------------------------- helpers
def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def tracker_ids(count: int) -> list[str]:
    """``t0`` … ``t{count-1}``."""
    return [f"t{i}" for i in range(count)]


def zenoh_config(mode: str, listen: list[str], connect: list[str]) -> zenoh.Config:
    """Loopback only, multicast scouting off."""
    config: zenoh.Config = zenoh.Config()
    for key, value in (
        ("mode", mode),
        ("scouting/multicast/enabled", False),
        ("listen/endpoints", listen),
        ("connect/endpoints", connect),
    ):
        config.insert_json5(key, json.dumps(value))
    return config


def cpu_seconds(pid: int) -> float:
    """utime + stime [s] of a process, from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = int(fields[11]) + int(fields[12])  # fields 14 and 15 of proc(5)
    return ticks / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    """Resident set size [MB] of a process, from /proc/PID/status."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def reduce_timer_slack() -> None:
    """Asks Linux for 1 ns timer slack so that paced sleeps wake on time (best effort)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK


def pose_bodies(rng: random.Random) -> list[bytes]:
    """JSON members of raw samples (position, orientation, stamp) of a wandering tracker."""
    bodies = []
    for i in range(BODIES):
        w, x, y, z = random_quat(rng)
        doc = {
            "position": {"x": rng.uniform(-3, 3), "y": rng.uniform(-3, 3), "z": rng.uniform(0, 2)},
            "orientation": {"x": x, "y": y, "z": z, "w": w},
            "stamp": 1765700000.0 + i / 1000.0,
        }
        bodies.append(json.dumps(doc, separators=(",", ":"))[1:-1].encode())
    return bodies


def seq_of(payload: bytes) -> int:
    """The ``seq`` of a raw sample or a homed pose (compact JSON, seq an integer)."""
    start = payload.index(b'"seq":') + 6
    end = payload.index(b",", start)
    return int(payload[start:end])


def read_line(stream: IO[str], expected: str, what: str) -> str:
    """The next line of ``stream``, which must start with ``expected``."""
    line = stream.readline()
    if not line.startswith(expected):
        raise RuntimeError(f"{what}: expected {expected!r}, got {line!r}")
    return line.rstrip("\n")


def wait_line(stream: IO[str], needle: str, timeout_s: float, what: str) -> None:
    """Reads ``stream`` in a thread until a line contains ``needle`` (then keeps draining)."""
    found = threading.Event()
    tail: list[str] = []

    def drain() -> None:
        for line in stream:
            tail.append(line.rstrip("\n"))
            del tail[:-40]
            if needle in line:
                found.set()

    threading.Thread(target=drain, daemon=True).start()
    if not found.wait(timeout_s):
        raise RuntimeError(f"{what} not ready after {timeout_s:g} s:\n" + "\n".join(tail))


# ------------------------------------------------------------------------------- roles
def role_relay(args: argparse.Namespace) -> int:
    """The bare relay: each raw payload republished unchanged (BLOCK) on the homed key."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda _s, _f: stop.set())
    with zenoh.open(zenoh_config("peer", [args.listen], [])) as session:
        entities: list[Any] = []
        for tracker in tracker_ids(args.trackers):
            publisher = session.declare_publisher(
                f"{PREFIX}/{tracker}/homed",
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )

            def forward(sample: zenoh.Sample, put: Callable[[Any], None] = publisher.put) -> None:
                put(sample.payload)

            # --direct: run on the Zenoh thread that received the sample (as the service's
            # raw subscribers do); the default hands each sample to a Python thread.
            handler = zenoh.handlers.Callback(forward, indirect=not args.direct)
            entities.append(publisher)
            entities.append(session.declare_subscriber(f"{PREFIX}/{tracker}/raw", handler))
        print("RELAY READY", flush=True)
        stop.wait()
        for entity in entities:
            entity.undeclare()
    return 0


SPLIT_PARTS = ("callback", "parse", "sample", "encode", "publish")
SPLIT_EVERY = 16  # one callback in this many is timed
SPLIT_NESTED = {  # timed calls inside each timed part, by kernel
    "python": {"callback": 4, "sample": 1},
    "native": {"callback": 3},
}


def role_split_service(args: argparse.Namespace) -> int:
    """``serve`` in this process, with the time spent in the parts of its raw callback.

    One callback in SPLIT_EVERY is timed with ``perf_counter_ns`` (the vDSO clock: no system
    call, whose kernel entry would slow the code after it) around ``TrackerServer._on_raw``
    (the callback), ``parse_raw``, ``TrackerCore.sample``,
    ``encode_pose`` and ``TrackerServer._publish`` (the put); with the native kernel
    (``TRACKER_HOMING_KERNEL``), ``NativeHoming.home`` (as "parse": parse, checks,
    transform and JSON) and ``TrackerCore.homed_elsewhere`` (as "sample": the bookkeeping)
    in their place. Each part's figure has the
    clock's own cost taken off: one read per part, two more per timed part inside it
    (measured at start, back to back). It is wall time on the thread that holds the GIL: CPU
    time but for preemption, and for the put also the waits of congestion control BLOCK.
    Writes the totals [ns], the timed callbacks, all callbacks and the cost of a read as JSON
    to ``--out`` when SIGTERM stops it.
    """
    from tracker_homing.core import tracker as core_tracker
    from tracker_homing.io import sample_kernel, tracker_server
    from tracker_homing.io import service as io_service
    from tracker_homing.io.settings import ServiceSettings

    nested = SPLIT_NESTED[sample_kernel.KERNEL]

    clock = time.perf_counter_ns

    def back_to_back() -> int:
        first = clock()
        return clock() - first

    read_ns = statistics.median(back_to_back() for _ in range(2001))
    totals: dict[str, float] = dict.fromkeys((*SPLIT_PARTS, "timed"), 0.0)
    callbacks = itertools.count(1)
    lock = threading.Lock()
    this_thread = threading.local()  # is the callback on this thread timed?

    def timed(part: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        own_cost = read_ns * (1 + 2 * nested.get(part, 0))

        def wrapper(*args: Any) -> Any:
            if part == "callback":
                this_thread.timing = next(callbacks) % SPLIT_EVERY == 0
            if not getattr(this_thread, "timing", False):
                return fn(*args)
            start = clock()
            try:
                return fn(*args)
            finally:
                spent = clock() - start - own_cost
                with lock:
                    totals[part] += spent
                    if part == "callback":
                        totals["timed"] += 1
                        this_thread.timing = False

        return wrapper

    patches: tuple[tuple[object, str, str], ...] = (
        (tracker_server.TrackerServer, "_on_raw", "callback"),
        (tracker_server, "parse_raw", "parse"),
        (core_tracker.TrackerCore, "sample", "sample"),
        (tracker_server, "encode_pose", "encode"),
        (tracker_server.TrackerServer, "_publish", "publish"),
    )
    if sample_kernel.KERNEL == "native":
        patches = (
            (tracker_server.TrackerServer, "_on_raw", "callback"),
            (sample_kernel.NativeHoming, "home", "parse"),
            (core_tracker.TrackerCore, "homed_elsewhere", "sample"),
            (tracker_server.TrackerServer, "_publish", "publish"),
        )
    for owner, name, part in patches:
        setattr(owner, name, timed(part, getattr(owner, name)))
    settings = ServiceSettings(
        trackers=tracker_ids(args.trackers),
        listen=[args.listen],
        homed_congestion="block",
        calibration_path=args.calibration_path,
    )
    io_service.configure_logging()
    code = io_service.run_service(settings, threading.Event())
    total = next(callbacks) - 1
    Path(args.out).write_text(json.dumps({**totals, "callbacks": total, "read_ns": read_ns}))
    return code


def role_publisher(args: argparse.Namespace) -> int:
    """Warm-up samples until ``GO`` on stdin, then ``--count`` samples (flood or paced).

    Warm-up samples carry ``seq >= count``; measured ones ``0 … count-1`` (tracker
    ``seq % trackers``). The put time of each measured sample goes to ``--out``.
    """
    reduce_timer_slack()
    bodies = pose_bodies(random.Random(args.seed))
    trackers = tracker_ids(args.trackers)
    n, count = len(trackers), args.count
    sent = np.zeros(count, dtype=np.int64)
    go = threading.Event()

    def wait_for_go() -> None:
        sys.stdin.readline()
        go.set()

    threading.Thread(target=wait_for_go, daemon=True).start()
    with zenoh.open(zenoh_config("client", [], [args.connect])) as session:
        publishers = [
            session.declare_publisher(
                f"{PREFIX}/{tracker}/raw",
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            for tracker in trackers
        ]
        puts = [p.put for p in publishers]
        print("PUBLISHER READY", flush=True)
        warm = count
        while not go.wait(WARMUP_PERIOD_S):
            for put in puts:
                put(b'{"seq":%d,%s}' % (warm, bodies[warm % BODIES]))
                warm += 1
        interval_ns = 0 if args.rate <= 0 else round(1e9 / args.rate)
        clock, sleep = time.monotonic_ns, time.sleep
        start = clock()
        for seq in range(count):
            payload = b'{"seq":%d,%s}' % (seq, bodies[seq % BODIES])
            if interval_ns:
                ahead = start + seq * interval_ns - clock()
                if ahead > 0:
                    sleep(ahead / 1e9)
            sent[seq] = clock()
            puts[seq % n](payload)
        elapsed = (clock() - start) / 1e9
        np.save(args.out, sent)
        print(json.dumps({"sent": count, "elapsed_s": elapsed}), flush=True)
        sys.stdin.readline()  # EXIT: stay connected until the receiver is done
        for publisher in publishers:
            publisher.undeclare()
    return 0


def role_receiver(args: argparse.Namespace) -> int:
    """Arrival times of ``seq`` 0 … count-1 on ``tracker/*/homed``, saved to ``--out``.

    Prints ``WARM`` once a warm-up sample of every tracker arrived, then waits for
    ``SENT N`` on stdin and for N samples (or ``IDLE_TIMEOUT_S`` without arrivals).
    """
    count, n = args.count, args.trackers
    arrived = np.zeros(count, dtype=np.int64)
    state = {"received": 0, "duplicates": 0, "last": time.monotonic()}
    warm_trackers: set[int] = set()
    warm = threading.Event()
    lock = threading.Lock()
    clock = time.monotonic_ns

    def on_sample(sample: zenoh.Sample) -> None:
        now = clock()
        seq = seq_of(sample.payload.to_bytes())
        with lock:
            state["last"] = now / 1e9
            if seq >= count:
                warm_trackers.add((seq - count) % n)
                if len(warm_trackers) == n:
                    warm.set()
            elif arrived[seq]:
                state["duplicates"] += 1
            else:
                arrived[seq] = now
                state["received"] += 1

    with zenoh.open(zenoh_config("client", [], [args.connect])) as session:
        subscriber = session.declare_subscriber(f"{PREFIX}/*/homed", on_sample)
        # --ros2: a ROS 2 subscriber's share of the traffic (pose and /tf), delivered to this
        # process and dropped in a Rust ring, so that the service's puts have a destination
        ros2 = [
            session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
            for key in (ROS2_KEYS if args.ros2 else ())
        ]
        print("RECEIVER READY", flush=True)
        if not warm.wait(READY_TIMEOUT_S):
            print("RECEIVER NO WARM-UP", flush=True)
            return 1
        print("WARM", flush=True)
        expected = int(read_line(sys.stdin, "SENT", "receiver").split()[1])
        while True:
            with lock:
                received, last = state["received"], state["last"]
            if received >= expected or time.monotonic() - last > IDLE_TIMEOUT_S:
                break
            time.sleep(0.02)
        subscriber.undeclare()
        for ros2_subscriber in ros2:
            ros2_subscriber.undeclare()
    np.save(args.out, arrived)
    with lock:
        print(json.dumps({"received": state["received"], "duplicates": state["duplicates"]}))
    return 0


# ------------------------------------------------------------------------ orchestrator
@dataclass
class Hub:
    """The process under test (relay or service) and its endpoint."""

    name: str
    proc: subprocess.Popen[str]
    endpoint: str
    rss_start_mb: float

    @property
    def pid(self) -> int:
        return self.proc.pid


@dataclass
class Result:
    """One case on one hub."""

    sent: int
    received: int
    duplicates: int
    send_rate: float
    rate: float
    latencies_us: npt.NDArray[np.float64]
    cpu_us_per_sample: float
    busiest_thread: str
    busiest_us_per_sample: float
    busiest_share: float  # of the wall time from the first put to the last arrival
    cpu_us_by_threads: dict[str, float]  # per sample, by thread_group()
    rss_before_mb: float
    rss_after_mb: float
    rss_series_mb: list[float] = field(default_factory=list)

    @property
    def lost(self) -> int:
        return self.sent - self.received

    def percentile(self, q: float) -> float:
        """Latency percentile [us] (NaN without samples)."""
        if not self.latencies_us.size:
            return float("nan")
        return float(np.percentile(self.latencies_us, q))


@dataclass(frozen=True)
class Case:
    """A load: trackers, samples, aggregate rate (0 floods)."""

    label: str
    trackers: int
    count: int
    rate_hz: float

    @property
    def relay_direct(self) -> bool:
        """The relay's fastest dispatch for this case: direct when paced, indirect when flooded."""
        return self.rate_hz > 0


def role_command(role: str, *extra: str) -> list[str]:
    """This script in one of its roles."""
    return [sys.executable, str(SCRIPT), "--role", role, *extra]


def service_command() -> list[str]:
    """``tracker-homing serve`` (the console script next to this interpreter)."""
    script = Path(sys.executable).with_name("tracker-homing")
    if script.exists():
        return [str(script), "serve"]
    return [sys.executable, "-m", "tracker_homing.cli", "serve"]


def homed_calibration(tracker: str) -> Calibration:
    """A homed and zeroed calibration (tilted, offset frame, turned zero) for ``tracker``."""
    core = homed_and_zeroed_tracker()
    return Calibration(
        prefix=PREFIX,
        tracker=tracker,
        saved_at=None,
        parameters=core.params,
        homing=core.state.homing,
        zero=core.state.zero,
    )


def write_calibrations(folder: Path, trackers: list[str]) -> None:
    """A homed and zeroed calibration file per tracker."""
    for tracker in trackers:
        save_calibration(folder / f"{tracker}.json", homed_calibration(tracker))


def thread_cpu_seconds(pid: int) -> dict[int, tuple[str, float]]:
    """Time on a CPU [s] of each thread of a process: {tid: (name, seconds)}.

    From /proc/PID/task/TID/schedstat (nanoseconds, finer than the 10 ms ticks of
    /proc/PID/stat). Zenoh's Rust threads are named rx-N, tx-N, net-N, …; Python
    threads keep the process name. A subscriber callback declared with
    ``indirect=False`` runs on the Zenoh rx thread that received the sample.
    """
    threads: dict[int, tuple[str, float]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            seconds = int((task / "schedstat").read_text().split()[0]) / 1e9
        except OSError:
            continue  # the thread ended meanwhile
        threads[int(task.name)] = (name, seconds)
    return threads


def busiest_thread(
    before: dict[int, tuple[str, float]], after: dict[int, tuple[str, float]]
) -> tuple[str, float]:
    """(name, CPU seconds) of the thread that ran most between two snapshots."""
    deltas = [(t - before.get(tid, (name, 0.0))[1], name) for tid, (name, t) in after.items()]
    seconds, name = max(deltas, default=(0.0, "-"))
    return name, seconds


ZENOH_THREADS = {"rx": "Zenoh rx", "tx": "Zenoh tx"}


def thread_group(name: str) -> str:
    """``Zenoh rx`` (receive, and the callbacks declared ``indirect=False``), ``Zenoh tx``
    (send) or ``other`` (Python threads, Zenoh's runtime and timers) for a thread name."""
    return ZENOH_THREADS.get(name.split("-")[0], "other") if "-" in name else "other"


def cpu_by_threads(
    before: dict[int, tuple[str, float]], after: dict[int, tuple[str, float]]
) -> dict[str, float]:
    """CPU seconds between two snapshots, summed by :func:`thread_group`."""
    groups: dict[str, float] = {}
    for tid, (name, seconds) in after.items():
        group = thread_group(name)
        groups[group] = groups.get(group, 0.0) + seconds - before.get(tid, (name, 0.0))[1]
    return groups


def hub_kernel(name: str, kernel: str | None = None) -> str:
    """The per-sample kernel a service hub runs: python for PYTHON_HUB, else ``kernel`` or
    the native one when it is installed."""
    if name == PYTHON_HUB:
        return "python"
    return kernel or ("native" if NATIVE_INSTALLED else "python")


@contextlib.contextmanager
def start_hub(
    name: str, trackers: int, folder: Path, *, direct: bool = False, kernel: str | None = None
) -> Iterator[Hub]:
    """Starts the relay (``direct`` callbacks or not) or the service (``service --ros2``
    with the ROS 2 node; :func:`hub_kernel`), waits until it serves, stops it afterwards."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    if name == "relay":
        cmd = role_command("relay", "--listen", endpoint, "--trackers", str(trackers))
        cmd += ["--direct"] if direct else []
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert proc.stdout is not None
        wait_line(proc.stdout, "RELAY READY", READY_TIMEOUT_S, "relay")
    else:
        if name == SPLIT_HUB:
            cmd = role_command("split-service", "--listen", endpoint, "--trackers", str(trackers))
            cmd += ["--out", str(folder / "split.json")]
        else:
            cmd = [*service_command(), "--listen", endpoint, "--homed-congestion", "block"]
            cmd += ["--ros2"] if name == ROS2_HUB else []
            for tracker in tracker_ids(trackers):
                cmd += ["--tracker", tracker]
        cmd += ["--calibration-path", str(folder / "{id}.json")]
        env = {**os.environ, KERNEL_ENV: hub_kernel(name, kernel)}
        proc = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env
        )
        assert proc.stderr is not None
        wait_line(proc.stderr, "serving ", READY_TIMEOUT_S, "service")
    try:
        yield Hub(name, proc, endpoint, rss_mb(proc.pid))
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def run_case(
    hub: Hub,
    case: Case,
    folder: Path,
    *,
    rss_every_s: float = 0.0,
    py_spy_to: Path | None = None,
) -> Result:
    """Runs one case through ``hub`` with a fresh publisher and receiver."""
    sent_file, arrived_file = folder / "sent.npy", folder / "arrived.npy"
    common = ["--connect", hub.endpoint, "--trackers", str(case.trackers)]
    common += ["--count", str(case.count)]
    pipes: dict[str, Any] = {"stdin": subprocess.PIPE, "stdout": subprocess.PIPE, "text": True}
    ros2 = ["--ros2"] if hub.name == ROS2_HUB else []
    receiver = subprocess.Popen(
        role_command("receiver", *common, *ros2, "--out", str(arrived_file)), **pipes
    )
    publisher = subprocess.Popen(
        role_command("publisher", *common, "--rate", str(case.rate_hz), "--out", str(sent_file)),
        **pipes,
    )
    spy: subprocess.Popen[bytes] | None = None
    assert receiver.stdin and receiver.stdout and publisher.stdin and publisher.stdout
    try:
        read_line(receiver.stdout, "RECEIVER READY", "receiver")
        read_line(publisher.stdout, "PUBLISHER READY", "publisher")
        read_line(receiver.stdout, "WARM", "receiver")
        if py_spy_to is not None:
            spy = start_py_spy(hub.pid, py_spy_to)
        rss_series: list[float] = []
        stop_sampling = threading.Event()

        def sample_rss() -> None:
            while not stop_sampling.wait(rss_every_s):
                rss_series.append(rss_mb(hub.pid))

        rss_before, cpu_before = rss_mb(hub.pid), cpu_seconds(hub.pid)
        threads_before = thread_cpu_seconds(hub.pid)
        wall_before = time.monotonic()
        if rss_every_s > 0:
            threading.Thread(target=sample_rss, daemon=True).start()
        publisher.stdin.write("GO\n")
        publisher.stdin.flush()
        report = json.loads(publisher.stdout.readline())
        receiver.stdin.write(f"SENT {report['sent']}\n")
        receiver.stdin.flush()
        received = json.loads(receiver.stdout.readline())
        cpu_after, rss_after = cpu_seconds(hub.pid), rss_mb(hub.pid)
        threads_after = thread_cpu_seconds(hub.pid)
        wall_s = time.monotonic() - wall_before
        stop_sampling.set()
        publisher.stdin.write("EXIT\n")
        publisher.stdin.flush()
        publisher.wait(30)
        receiver.wait(30)
    finally:
        if spy is not None:
            spy.send_signal(signal.SIGINT)
            spy.wait(30)
        for proc in (publisher, receiver):
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
    sent_at: Int64Array = np.load(sent_file)
    arrived_at: Int64Array = np.load(arrived_file)
    mask = arrived_at > 0
    arrivals = arrived_at[mask]
    span_s = (int(arrivals.max()) - int(arrivals.min())) / 1e9 if arrivals.size > 1 else 0.0
    n_received = int(received["received"])
    per_sample = 1e6 / max(n_received, 1)
    busiest_name, busiest_s = busiest_thread(threads_before, threads_after)
    return Result(
        sent=int(report["sent"]),
        received=n_received,
        duplicates=int(received["duplicates"]),
        send_rate=report["sent"] / report["elapsed_s"],
        rate=(n_received - 1) / span_s if span_s > 0 else 0.0,
        latencies_us=(arrivals - sent_at[mask]) / 1000.0,
        cpu_us_per_sample=(cpu_after - cpu_before) * per_sample,
        busiest_thread=busiest_name,
        cpu_us_by_threads={
            group: seconds * per_sample
            for group, seconds in cpu_by_threads(threads_before, threads_after).items()
        },
        busiest_us_per_sample=busiest_s * per_sample,
        busiest_share=busiest_s / wall_s,
        rss_before_mb=rss_before,
        rss_after_mb=rss_after,
        rss_series_mb=rss_series,
    )


# --------------------------------------------------------------------------- profiling
def start_py_spy(pid: int, out: Path) -> subprocess.Popen[bytes] | None:
    """py-spy sampling ``pid`` into ``out`` (raw format), or None when py-spy is missing."""
    exe = Path(sys.executable).with_name("py-spy")
    if not exe.exists():
        print("  (py-spy is not installed in this environment: no profile)")
        return None
    cmd = [str(exe), "record", "--gil", "--nonblocking", "--rate", "500", "--format", "raw"]
    cmd += ["--output", str(out), "--pid", str(pid)]
    spy = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)  # py-spy attaches; the stream has not started yet
    return spy


def py_spy_summary(raw: Path, top: int = 14) -> list[str]:
    """The functions with most samples of a py-spy raw profile (self and inclusive).

    Recorded with ``--gil``: only the thread holding the GIL is sampled, so the shares
    are of the time the interpreter was busy. Native time (Zenoh's put, orjson) counts
    as the self time of the Python function that called it.
    """
    if not raw.exists():
        return ["  (no py-spy profile recorded)"]
    own: dict[str, int] = {}
    inclusive: dict[str, int] = {}
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack:
            continue
        n = int(count)
        total += n
        frames = [
            frame.split(" (")[0]
            for frame in stack.split(";")
            if not frame.startswith(("Thread.", "<module>"))
        ] or ["(native, no Python frame)"]
        own[frames[-1]] = own.get(frames[-1], 0) + n
        for frame in set(frames):
            inclusive[frame] = inclusive.get(frame, 0) + n
    lines = [f"  {'function':<44}{'self':>8}{'incl.':>8}   (% of {total} samples)"]
    for name, n in sorted(inclusive.items(), key=lambda kv: -kv[1])[:top]:
        lines.append(f"  {name[:44]:<44}{own.get(name, 0) / total:>8.0%}{n / total:>8.0%}")
    return lines


def stage_costs(folder: Path, samples: int) -> list[tuple[str, float]]:
    """CPU time per sample [us] of each step of the service's raw path, in this process
    (thread time over ``samples`` calls each, after a warm-up).

    The put is one ``Publisher.put`` of a homed payload to a peer that subscribes (BLOCK, as
    in the floods); ``TrackerServer.ingest(parse_raw(...))`` is the raw callback without
    Zenoh's delivery: lock, outbox, clocks, core, encode and put.
    """
    from datetime import datetime, timezone

    from tracker_homing.contract.params import HomingParams
    from tracker_homing.contract.payloads import ServiceInfo
    from tracker_homing.core.samples import Sample
    from tracker_homing.core.tracker import TrackerCore
    from tracker_homing.io.calibration_store import load_calibration
    from tracker_homing.io.sample_kernel import native_homing
    from tracker_homing.io.tracker_server import TrackerServer
    from tracker_homing.wire.pose_json import encode_pose
    from tracker_homing.wire.raw_json import parse_raw

    path = folder / "t0.json"  # homed and zeroed (write_calibrations)
    bodies = pose_bodies(random.Random(7))
    payloads = [b'{"seq":%d,%s}' % (i, body) for i, body in enumerate(bodies)]
    parsed = [s for s in map(parse_raw, payloads) if isinstance(s, Sample)]
    assert len(parsed) == len(payloads)
    core = homed_and_zeroed_tracker()
    poses = [core.feed(sample, 1.0)[0] for sample in parsed]
    encoded = [encode_pose("t0", pose) for pose in poses]

    def cost(step: Callable[[int], object]) -> float:
        """The median of five passes of ``samples // 5`` calls (the host's speed drifts)."""
        for i in range(1000):
            step(i % BODIES)
        passes = []
        for _ in range(5):
            start = time.thread_time()
            for i in range(samples // 5):
                step(i % BODIES)
            passes.append((time.thread_time() - start) / (samples // 5) * 1e6)
        return statistics.median(passes)

    def tracker_core(session: zenoh.Session) -> TrackerCore:
        """A core of tracker t0 as ``serve`` makes it; the caller loads its file."""
        info = ServiceInfo(
            zid=str(session.info.zid()),
            host="bench",
            pid=os.getpid(),
            started_at=datetime.now(timezone.utc),
        )
        return TrackerCore(
            PREFIX,
            "t0",
            HomingParams(),
            loss_timeout_s=60.0,
            calibration_path=str(path),
            service=info,
            version="bench",
        )

    parse = cost(lambda i: parse_raw(payloads[i]))
    feed = cost(lambda i: core.feed(parsed[i], 1.0))
    encode = cost(lambda i: encode_pose("t0", poses[i]))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        zenoh.open(zenoh_config("peer", [endpoint], [])) as session,
        zenoh.open(zenoh_config("peer", [], [endpoint])) as peer,
    ):
        tracker = tracker_core(session)
        tracker.load_at_start(load_calibration(path, "t0", PREFIX), time.time())
        sample_cost = cost(lambda i: tracker.sample(parsed[i], 1.0, 1.0))
        native_rows: list[tuple[str, float]] = []
        output = tracker.homing.output_state()
        native = native_homing("t0")
        if native is not None and output is not None:
            native_rows += [
                (
                    "native home() (parse, checks, transform, JSON)",
                    cost(lambda i: native.home(payloads[i], 65_536, output, 1, 1.0)),
                ),
                (
                    "TrackerCore.homed_elsewhere (tracking etc.)",
                    cost(lambda i: tracker.homed_elsewhere(i, 1.0, 1.0, 1.0, None)),
                ),
            ]
        subscriber = peer.declare_subscriber(f"{PREFIX}/t0/homed", zenoh.handlers.RingChannel(1))
        publisher = session.declare_publisher(
            f"{PREFIX}/t0/homed",
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        wait_for_subscriber(publisher)
        put = cost(lambda i: publisher.put(encoded[i]))
        publisher.undeclare()
        server = TrackerServer(  # start() loads the file
            tracker_core(session),
            path,
            max_payload_bytes=65_536,
            homed_congestion=zenoh.CongestionControl.BLOCK,
        )
        server.start(session)
        try:
            ingest = cost(lambda i: server.ingest(parse_raw(payloads[i])))
            if native is not None:
                native_rows.append(
                    (
                        "TrackerServer, native kernel's path, all",
                        cost(lambda i: server._ingest_native(payloads[i], None)),
                    )
                )
        finally:
            server.close()
            subscriber.undeclare()
    rows = [
        ("parse_raw (orjson.loads + checks)", parse),
        ("TrackerHoming.feed (transform, angles)", feed),
        ("TrackerCore.sample (feed + tracking + encode)", sample_cost),
        ("encode_pose (orjson.dumps)", encode),
        ("Publisher.put to a subscribed peer (BLOCK)", put),
        ("TrackerServer.ingest(parse_raw(...)), all", ingest),
        *native_rows,
    ]
    if importlib.util.find_spec("rosbags") is not None:
        rows += ros2_stage_costs(poses, cost)
    return rows


def wait_for_subscriber(publisher: zenoh.Publisher) -> None:
    """Waits until ``publisher`` has a matching subscriber (fails after READY_TIMEOUT_S)."""
    matched = threading.Event()
    listener = publisher.declare_matching_listener(
        lambda status: matched.set() if status.matching else None
    )
    try:
        status: Any = publisher.matching_status  # a MatchingStatus at runtime (stub: bool)
        if not (status.matching or matched.wait(READY_TIMEOUT_S)):
            raise RuntimeError("the bench's own subscriber never matched the publisher")
    finally:
        listener.undeclare()


def ros2_stage_costs(
    poses: list[Any], cost: Callable[[Callable[[int], object]], float]
) -> list[tuple[str, float]]:
    """What ``--ros2`` adds per pose: the two CDR encodings, then the whole listener call."""
    from tracker_homing.io.ros2_node import Ros2Node
    from tracker_homing.io.settings import ServiceSettings
    from tracker_homing.wire import ros2_messages as ros

    cdr = ros.PoseCdr("t0", "cell", "tracker_base")

    def by_rosbags(i: int) -> object:
        pose = poses[i]
        stamped = ros.serialize(ros.pose_stamped(pose, "cell"), ros.POSE_STAMPED)
        return stamped, ros.serialize(ros.pose_transform(pose, "cell", "t0"), ros.TF_MESSAGE)

    costs = [
        ("ROS 2: PoseStamped + TFMessage, PoseCdr", cost(lambda i: cdr.encode(poses[i], True))),
        ("ROS 2: the same by rosbags (reference)", cost(by_rosbags)),
    ]
    with zenoh.open(zenoh_config("peer", [], [])) as session:
        node = Ros2Node(session, ServiceSettings(ros2=True, trackers=["t0"], ros2_domain=0))
        try:
            costs.append(
                (
                    "ROS 2: Ros2Node.on_pose (encode, 2 puts)",
                    cost(lambda i: node.on_pose("t0", poses[i], True)),
                )
            )
        finally:
            node.close()
    return costs


# ------------------------------------------------------------------------------ report
def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def counts(result: Result) -> str:
    """sent/received/lost (and duplicates, if any)."""
    dup = f", {result.duplicates} dup" if result.duplicates else ""
    return f"{result.sent}/{result.received}/{result.lost}{dup}"


def versions() -> str:
    import orjson

    from tracker_homing import __version__

    zenoh_version = getattr(zenoh, "__version__", "1.10.2")
    return (
        f"tracker-homing {__version__}, zenoh {zenoh_version}, numpy {np.__version__}, "
        f"orjson {orjson.__version__}"
    )


def row(label: str, relay: str, service: str, delta: str = "", python: str = "") -> str:
    return f"{label:<34}{relay:>17}{service:>17}{delta:>19}  {python:>17}".rstrip()


def report_table(results: dict[tuple[str, str], Result], cases: list[Case]) -> str:
    """Relay and service side by side, with ratios and added latency; the Python kernel's
    figures in a last column when the service ran the native one."""
    native = NATIVE_INSTALLED
    lines = [
        row(
            "",
            "relay",
            "service" + (" native" if native else ""),
            "service vs relay",
            "python kernel" if any(hub == PYTHON_HUB for _, hub in results) else "",
        )
    ]
    for case in cases:
        relay, service = results[case.label, "relay"], results[case.label, "service"]
        python = results.get((case.label, PYTHON_HUB))

        lines.append(case.label)
        lines.append(
            row(
                "  sent/received/lost",
                counts(relay),
                counts(service),
                "",
                "" if python is None else counts(python),
            )
        )
        if case.rate_hz == 0:
            ratio = service.rate / relay.rate if relay.rate else 0.0
            lines.append(
                row(
                    "  throughput [samples/s]",
                    f"{relay.rate:,.0f}",
                    f"{service.rate:,.0f}",
                    f"x {ratio:.2f}",
                    ""
                    if python is None
                    else f"{python.rate:,.0f} x {python.rate / (relay.rate or 1):.2f}",
                )
            )
            lines.append(
                row(
                    "  publisher put rate [samples/s]",
                    f"{relay.send_rate:,.0f}",
                    f"{service.send_rate:,.0f}",
                    "",
                    "" if python is None else f"{python.send_rate:,.0f}",
                )
            )
        queueing = " (queueing)" if case.rate_hz == 0 else ""
        for name, q in (("median", 50.0), ("p99", 99.0), ("max", 100.0)):
            r, s = relay.percentile(q), service.percentile(q)
            lines.append(
                row(
                    f"  latency {name}{queueing} [us]",
                    f"{r:,.0f}",
                    f"{s:,.0f}",
                    f"{s - r:+,.0f}",
                    ""
                    if python is None
                    else f"{python.percentile(q):,.0f} {python.percentile(q) - r:+,.0f}",
                )
            )
        lines.append(
            row(
                "  hub CPU per sample [us]",
                f"{relay.cpu_us_per_sample:.1f}",
                f"{service.cpu_us_per_sample:.1f}",
                f"{service.cpu_us_per_sample - relay.cpu_us_per_sample:+.1f}",
                "" if python is None else f"{python.cpu_us_per_sample:.1f}",
            )
        )
        lines.append(
            row(
                "    busiest thread [us], busy",
                f"{relay.busiest_us_per_sample:.1f} {relay.busiest_share:.0%}",
                f"{service.busiest_us_per_sample:.1f} {service.busiest_share:.0%}",
                f"({relay.busiest_thread}, {service.busiest_thread})",
                ""
                if python is None
                else f"{python.busiest_us_per_sample:.1f} {python.busiest_share:.0%}",
            )
        )
        lines.append(
            row(
                "  hub RSS before -> after [MB]",
                f"{relay.rss_before_mb:.1f} -> {relay.rss_after_mb:.1f}",
                f"{service.rss_before_mb:.1f} -> {service.rss_after_mb:.1f}",
                "",
                ""
                if python is None
                else f"{python.rss_before_mb:.1f} -> {python.rss_after_mb:.1f}",
            )
        )
    return "\n".join(lines)


def ros2_table(results: dict[tuple[str, str], Result], cases: list[Case]) -> str:
    """``serve`` and ``serve --ros2`` side by side: what the ROS 2 node adds per pose."""
    lines = [row("", "serve", "serve --ros2", "--ros2 adds")]
    for case in cases:
        plain, ros2 = results[case.label, "service"], results[case.label, ROS2_HUB]
        lines.append(case.label)
        lines.append(row("  sent/received/lost", counts(plain), counts(ros2)))
        if case.rate_hz == 0:
            ratio = ros2.rate / plain.rate if plain.rate else 0.0
            lines.append(
                row(
                    "  throughput [samples/s]",
                    f"{plain.rate:,.0f}",
                    f"{ros2.rate:,.0f}",
                    f"x {ratio:.2f}",
                )
            )
        for name, q in (("median", 50.0), ("p99", 99.0)):
            a, b = plain.percentile(q), ros2.percentile(q)
            lines.append(row(f"  latency {name} [us]", f"{a:,.0f}", f"{b:,.0f}", f"{b - a:+,.0f}"))
        lines.append(
            row(
                "  hub CPU per sample [us]",
                f"{plain.cpu_us_per_sample:.1f}",
                f"{ros2.cpu_us_per_sample:.1f}",
                f"{ros2.cpu_us_per_sample - plain.cpu_us_per_sample:+.1f}",
            )
        )
    return "\n".join(lines)


def cpu_split(
    results: dict[tuple[str, str], Result],
    cases: list[Case],
    splits: dict[tuple[str, str], tuple[Result, dict[str, float]]],
) -> list[str]:
    """Where the service's time goes in each flood, for each kernel: the raw callback split
    into its parts, timed inside the live service (:func:`role_split_service`), and each
    thread's CPU from /proc/PID/task/*/schedstat in the same run. The relay's CPU is from
    its own run of the case."""
    labels = [case.label.split(",")[1].strip() for case in cases]
    rows: dict[tuple[str, str], list[float]] = {}
    kernels = sorted({kernel for _, kernel in splits}, reverse=True)  # python, then native
    for kernel in kernels:
        for case in cases:
            flood, ns = splits[case.label, kernel]
            us = {part: ns[part] / 1000.0 / max(ns["timed"], 1) for part in SPLIT_PARTS}
            threads = flood.cpu_us_by_threads
            untimed = results.get((case.label, PYTHON_HUB if kernel == "python" else "service"))
            if kernel == "python" and not NATIVE_INSTALLED:
                untimed = results[case.label, "service"]
            if kernel == "native":
                core = (
                    ("  native home (parse .. homed JSON)", us["parse"]),
                    ("  core bookkeeping (homed_elsewhere)", us["sample"]),
                )
            else:
                core = (
                    (
                        "  core (parse_raw, TrackerCore.sample)",
                        us["parse"] + us["sample"] - us["encode"],
                    ),
                    ("  encode (encode_pose)", us["encode"]),
                )
            parts = (
                (f"{kernel} kernel: raw callback (wall, rx thread)", us["callback"]),
                *core,
                ("  put (Publisher.put, and BLOCK waits)", us["publish"]),
                (
                    "  other (lock, outbox, clocks)",
                    us["callback"] - us["parse"] - us["sample"] - us["publish"],
                ),
                ("  CPU: Zenoh rx threads (with callback)", threads.get("Zenoh rx", 0.0)),
                ("  CPU: Zenoh tx threads (sending)", threads.get("Zenoh tx", 0.0)),
                ("  CPU: other threads", threads.get("other", 0.0)),
                ("  CPU: the service, all", flood.cpu_us_per_sample),
                (
                    "  CPU: the service, untimed run",
                    float("nan") if untimed is None else untimed.cpu_us_per_sample,
                ),
            )
            for name, value in parts:
                rows.setdefault((kernel, name), []).append(value)
    for case in cases:
        rows.setdefault(("", "CPU: the relay, all"), []).append(
            results[case.label, "relay"].cpu_us_per_sample
        )
    lines = [
        "where the service's time goes in the floods [us per sample], from an extra run of",
        f"each: one raw callback in {SPLIT_EVERY} timed inside the live service (wall time on",
        "Zenoh's rx thread, the clock's own cost taken off), and each thread's CPU (/proc):",
        f"  {'':<46}" + "".join(f"{label:>14}" for label in labels),
    ]
    for (_kernel, name), values in rows.items():
        lines.append(f"  {name:<46}" + "".join(f"{v:>14.1f}" for v in values))
    lines.append("  One thread at a time runs Python (the GIL): the raw callback's Python work")
    lines.append("  bounds the service's throughput; the bare relay does none of it.")
    return lines


def targets(
    results: dict[tuple[str, str], Result],
    throughput_cases: list[Case],
    latency_cases: list[Case],
    sustained: Result,
    sustained_case: Case,
) -> list[str]:
    """PASS/MISS per target."""
    lines = ["targets:"]
    for case in throughput_cases:
        relay, service = results[case.label, "relay"], results[case.label, "service"]
        ratio = service.rate / relay.rate if relay.rate else 0.0
        lines.append(
            f"  {verdict(ratio >= THROUGHPUT_RATIO)}  {case.label}: service/relay "
            f"{ratio:.2f} (target >= {THROUGHPUT_RATIO})"
        )
    for case in latency_cases:
        relay, service = results[case.label, "relay"], results[case.label, "service"]
        median = service.percentile(50) - relay.percentile(50)
        p99 = service.percentile(99) - relay.percentile(99)
        lines.append(
            f"  {verdict(median <= MEDIAN_ADDED_US)}  {case.label}: median added "
            f"{median:+.0f} us (target <= {MEDIAN_ADDED_US:.0f} us)"
        )
        lines.append(
            f"  {verdict(p99 <= P99_ADDED_US)}  {case.label}: p99 added "
            f"{p99:+.0f} us (target <= {P99_ADDED_US:.0f} us)"
        )
    every = all(r.lost == 0 and r.duplicates == 0 for r in results.values())
    lines.append(f"  {verdict(every)}  no sample lost or duplicated in any relay/service case")
    lost_ok = sustained.lost == 0 and sustained.duplicates == 0
    lines.append(
        f"  {verdict(lost_ok)}  {sustained_case.label}: {sustained.lost} lost of {sustained.sent:,}"
    )
    growth = sustained.rss_after_mb - sustained.rss_before_mb
    lines.append(
        f"  {verdict(abs(growth) <= RSS_FLAT_MB)}  memory flat over the sustained run: "
        f"{growth:+.1f} MB (target within {RSS_FLAT_MB:.0f} MB)"
    )
    return lines


def main_bench(args: argparse.Namespace) -> int:
    quick = args.quick
    flood_count = args.count or (20_000 if quick else 100_000)
    latency_s = 2.0 if quick else args.latency_s
    sustained_s = args.sustained_s if args.sustained_s is not None else (5.0 if quick else 60.0)
    throughput_cases = [
        Case("throughput, 1 tracker, flood", 1, flood_count, 0.0),
        Case("throughput, 10 trackers, flood", 10, flood_count, 0.0),
    ]
    latency_cases = [
        Case("latency, 1 tracker @ 1 kHz", 1, round(latency_s * 1000), 1000.0),
        Case("latency, 10 trackers @ 1 kHz each", 10, round(latency_s * 10_000), 10_000.0),
    ]
    sustained_case = Case(
        f"sustained, {SUSTAINED_TRACKERS} trackers @ 1 kHz each, {sustained_s:g} s",
        SUSTAINED_TRACKERS,
        round(sustained_s * SUSTAINED_RATE_HZ * SUSTAINED_TRACKERS),
        SUSTAINED_RATE_HZ * SUSTAINED_TRACKERS,
    )
    print("tracker-homing service benchmark: bare Zenoh relay vs `tracker-homing serve`")
    print(f"  machine: {cpu_model()}, {os.cpu_count()} cores, {platform.platform()}")
    print(f"  python:  {platform.python_implementation()} {platform.python_version()}")
    print(f"  libs:    {versions()}")
    if NATIVE_INSTALLED:
        print("  kernels: service = the native kernel (tracker_homing_native); the Python kernel")
        print(f"           (TRACKER_HOMING_KERNEL=python) in the last column, {PYTHON_HUB!r}")
    else:
        print("  kernels: the Python kernel only (tracker_homing_native is not installed:")
        print("           make native)")
    print("  setup:   publisher -> hub -> receiver: 3 processes sharing the cores, tcp/127.0.0.1,")
    print("           congestion control BLOCK on every publisher (relay, service, publisher);")
    print("           hub = a bare Python relay (republishes each raw payload unchanged) or")
    print("           `tracker-homing serve --homed-congestion block`, homed and zeroed;")
    print("           the service runs its raw callbacks on Zenoh's receiving thread")
    print("           (zenoh.handlers.Callback(f, indirect=False)); the relay uses the faster")
    print("           of the two dispatches for each case: a Python thread (zenoh's default)")
    print("           for the floods, the receiving thread (indirect=False) for latency")
    print("           relay and service alternate case by case, same publisher and receiver")
    print(f"  flood:   {flood_count:,} samples as fast as BLOCK lets them through, round robin")
    print("           over the trackers; throughput = received / (last - first arrival)")
    print(f"  latency: paced publisher (not a flood), {latency_s:g} s per case; from the raw put")
    print("           to the output's arrival at the receiver, CLOCK_MONOTONIC in both processes")
    print()
    results: dict[tuple[str, str], Result] = {}
    profile_lines: list[str] = []
    ros2_hubs = (ROS2_HUB,) if args.ros2_cases and importlib.util.find_spec("rosbags") else ()
    python_hubs = (PYTHON_HUB,) if NATIVE_INSTALLED else ()
    split_kernels = ("python", "native") if NATIVE_INSTALLED else ("python",)
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        folder = Path(tmp)
        write_calibrations(folder, tracker_ids(SUSTAINED_TRACKERS))
        for case in [*throughput_cases, *latency_cases]:
            for hub_name in ("relay", "service", *python_hubs, *ros2_hubs):
                with start_hub(hub_name, case.trackers, folder, direct=case.relay_direct) as hub:
                    results[case.label, hub_name] = run_case(hub, case, folder)
                done = results[case.label, hub_name]
                print(f"  ran {case.label:<34} {hub_name:<14} {counts(done)}", flush=True)
        with start_hub("service", SUSTAINED_TRACKERS, folder) as hub:
            sustained_rss_start = hub.rss_start_mb
            every = max(sustained_s / 12.0, 0.5)
            sustained = run_case(hub, sustained_case, folder, rss_every_s=every)
        print(f"  ran {sustained_case.label} service {counts(sustained)}", flush=True)
        sustained_ros2: Result | None = None
        if ros2_hubs:
            with start_hub(ROS2_HUB, SUSTAINED_TRACKERS, folder) as hub:
                sustained_ros2 = run_case(hub, sustained_case, folder)
            print(f"  ran {sustained_case.label} {ROS2_HUB} {counts(sustained_ros2)}", flush=True)
        splits: dict[tuple[str, str], tuple[Result, dict[str, float]]] = {}
        for case in throughput_cases:
            for kernel in split_kernels:
                with start_hub(SPLIT_HUB, case.trackers, folder, kernel=kernel) as hub:
                    flood = run_case(hub, case, folder)
                split = json.loads((folder / "split.json").read_text())
                splits[case.label, kernel] = (flood, split)
                print(f"  ran {case.label:<34} {SPLIT_HUB}, {kernel} {counts(flood)}", flush=True)
        if args.py_spy:
            profile = throughput_cases[0]
            with start_hub("service", profile.trackers, folder) as hub:
                run_case(hub, profile, folder, py_spy_to=folder / "py-spy.txt")
            profile_lines = py_spy_summary(folder / "py-spy.txt")
        stages = stage_costs(folder, 20_000 if quick else 100_000)
    print()
    print(report_table(results, [*throughput_cases, *latency_cases]))
    print()
    if ros2_hubs:
        print("ROS 2: `serve` vs `serve --ros2` (PoseStamped + TFMessage per pose, to a subscriber")
        print("of each in the receiver process; same cases, run right after each other):")
        print(ros2_table(results, [*throughput_cases, *latency_cases]))
        if sustained_ros2 is not None:
            print(
                f"{sustained_case.label}, {ROS2_HUB}: sent/received/lost "
                f"{counts(sustained_ros2)}; CPU {sustained_ros2.cpu_us_per_sample:.1f} us per "
                f"sample (serve: {sustained.cpu_us_per_sample:.1f}); latency median "
                f"{sustained_ros2.percentile(50):.0f} us, "
                f"p99 {sustained_ros2.percentile(99):.0f} us"
            )
        print()
    print(f"{sustained_case.label}, service:")
    print(
        f"  sent/received/lost {counts(sustained)}; {sustained.rate:,.0f} samples/s; latency "
        f"median {sustained.percentile(50):.0f} us, p99 {sustained.percentile(99):.0f} us, "
        f"max {sustained.percentile(100):.0f} us"
    )
    print(f"  CPU {sustained.cpu_us_per_sample:.1f} us per sample (paced, wake-ups included)")
    series = " ".join(f"{v:.1f}" for v in sustained.rss_series_mb)
    print(
        f"  RSS [MB]: service started {sustained_rss_start:.1f}, stream start "
        f"{sustained.rss_before_mb:.1f}, end {sustained.rss_after_mb:.1f}; during: {series}"
    )
    print()
    print("where the service's time goes (one core, in this process, CPU time per sample):")
    for name, micros in stages:
        print(f"  {name:<46}{micros:>6.2f} us")
    print()
    for line in cpu_split(results, throughput_cases, splits):
        print(line)
    if profile_lines:
        print()
        print(f"py-spy profile of the service ({throughput_cases[0].label}):")
        for line in profile_lines:
            print(line)
    print()
    for line in targets(results, throughput_cases, latency_cases, sustained, sustained_case):
        print(line)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="short runs (20k flood, 2 s, 5 s)")
    parser.add_argument("--count", type=int, help="samples per flood case (default 100000)")
    parser.add_argument("--latency-s", type=float, default=5.0, help="length of a latency case")
    parser.add_argument(
        "--sustained-s", type=float, help="length of the sustained run (default 60, quick 5)"
    )
    parser.add_argument(
        "--py-spy", action="store_true", help="also profile the service in a flood (needs py-spy)"
    )
    parser.add_argument(
        "--no-ros2",
        dest="ros2_cases",
        action="store_false",
        help="skip the `serve --ros2` cases (they need the ros2 extra)",
    )
    hidden = argparse.SUPPRESS
    parser.add_argument(
        "--role", choices=("relay", "split-service", "publisher", "receiver"), help=hidden
    )
    parser.add_argument("--calibration-path", help=hidden)
    parser.add_argument("--listen", help=hidden)
    parser.add_argument("--connect", help=hidden)
    parser.add_argument("--trackers", type=int, default=1, help=hidden)
    parser.add_argument("--rate", type=float, default=0.0, help=hidden)
    parser.add_argument("--seed", type=int, default=20251214, help=hidden)
    parser.add_argument("--out", help=hidden)
    parser.add_argument("--direct", action="store_true", help=hidden)
    parser.add_argument("--ros2", action="store_true", help=hidden)
    args = parser.parse_args(argv)
    if args.role == "relay":
        return role_relay(args)
    if args.role == "split-service":
        return role_split_service(args)
    if args.role == "publisher":
        return role_publisher(args)
    if args.role == "receiver":
        return role_receiver(args)
    return main_bench(args)


if __name__ == "__main__":
    sys.exit(main())
