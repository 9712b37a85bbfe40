"""Sustained throughput of the core (``make bench-core``): samples/s on one core.

A tracker is homed and zeroed (every output goes through R_bc, P1 and the zero
offset), then fed realistic raw samples for ``--runs`` runs of ``--seconds``
each:

- ``parse+feed (quaternion)``: :func:`parse_raw` of JSON bytes + :meth:`TrackerHoming.feed`;
- ``parse+feed (rotmat)``: the same with ``rotmat`` samples;
- ``feed``: :meth:`TrackerHoming.feed` alone, on already parsed samples;
- ``parse (quaternion)``: :func:`parse_raw` alone.

It prints the best and median rate of each and the machine. A figure, not a
test: nothing here asserts a speed. ``--profile`` adds a cProfile of parse+feed.
"""

from __future__ import annotations

import argparse
import cProfile
import math
import platform
import pstats
import random
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import orjson

from tracker_homing.contract.params import HomingParams
from tracker_homing.core.homing import Proposal, TrackerHoming
from tracker_homing.core.rotations import Quat, Vec3
from tracker_homing.core.samples import Sample
from tracker_homing.wire.raw_json import parse_raw

TARGET = 100_000  # samples/s the core must sustain on one core (issue 2)
PAYLOADS = 4096  # distinct payloads cycled through (like a live stream, not one cached object)
CHECK_EVERY = 1024  # samples between clock reads


def cpu_model() -> str:
    """The CPU model from /proc/cpuinfo (or the platform's guess)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def random_quat(rng: random.Random) -> Quat:
    """A uniform unit quaternion (w, x, y, z)."""
    q = [rng.gauss(0.0, 1.0) for _ in range(4)]
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_rows(q: Quat) -> list[list[float]]:
    """Rotation matrix rows of a unit quaternion (as a tracker driver would send them)."""
    w, x, y, z = q
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


def payloads(rng: random.Random, rotmat: bool) -> list[bytes]:
    """Raw samples of a tracker wandering through a cell: full-precision floats, stamp, seq."""
    out: list[bytes] = []
    for seq in range(PAYLOADS):
        q = random_quat(rng)
        doc: dict[str, object] = {
            "position": {"x": rng.uniform(-3, 3), "y": rng.uniform(-3, 3), "z": rng.uniform(0, 2)}
        }
        if rotmat:
            doc["rotmat"] = quat_rows(q)
        else:
            doc["orientation"] = {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}
        doc["stamp"] = 1765700000.0 + seq / 250.0
        doc["seq"] = seq
        out.append(orjson.dumps(doc))
    return out


def homed_and_zeroed_tracker() -> TrackerHoming:
    """A tracker homed on a tilted, offset frame and zeroed on a turned pose."""
    th = TrackerHoming(HomingParams(avg_samples=10))
    now = 0.0

    def window(command: Callable[[float], object], p: Vec3, q: Quat) -> None:
        nonlocal now
        assert command(now) is None
        finished = None
        for _ in range(10):
            now += 0.004
            _pose, finished = th.feed(Sample(p, q), now)
        if isinstance(finished, Proposal):
            th.accept(finished)
        else:
            assert finished is not None and finished.ok, finished

    tilt = (0.96, 0.1, -0.2, 0.17)
    n = math.sqrt(sum(c * c for c in tilt))
    tilt = (tilt[0] / n, tilt[1] / n, tilt[2] / n, tilt[3] / n)
    window(th.start_teach, (1.2, -0.7, 0.9), tilt)
    window(th.start_teach, (2.0, -0.2, 1.0), tilt)
    window(th.start_teach, (1.0, 0.3, 0.95), tilt)
    window(th.start_zero, (1.5, 0.0, 1.1), (0.8, 0.0, 0.6, 0.0))
    assert th.home_done and th.zero_done
    return th


def rate(loop: Callable[[int], int], seconds: float) -> float:
    """Samples/s of ``loop(count)`` (which returns how many it handled) over ``seconds``."""
    done = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        done += loop(CHECK_EVERY)
        now = time.perf_counter()
        if now >= deadline:
            return done / (now - start)


def parse_and_feed(th: TrackerHoming, data: list[bytes]) -> Callable[[int], int]:
    """A loop over ``data``: parse_raw then feed, on a simulated 250 Hz clock."""
    i, now, size = 0, 1000.0, len(data)

    def loop(count: int) -> int:
        nonlocal i, now
        feed = th.feed
        for _ in range(count):
            sample = parse_raw(data[i % size])
            if isinstance(sample, Sample):
                feed(sample, now)
            i += 1
            now += 0.004
        return count

    return loop


def feed_only(th: TrackerHoming, samples: list[Sample]) -> Callable[[int], int]:
    """A loop over already parsed ``samples``: feed alone."""
    i, now, size = 0, 1000.0, len(samples)

    def loop(count: int) -> int:
        nonlocal i, now
        feed = th.feed
        for _ in range(count):
            feed(samples[i % size], now)
            i += 1
            now += 0.004
        return count

    return loop


def parse_only(data: list[bytes]) -> Callable[[int], int]:
    """A loop over ``data``: parse_raw alone."""
    i, size = 0, len(data)

    def loop(count: int) -> int:
        nonlocal i
        for _ in range(count):
            parse_raw(data[i % size])
            i += 1
        return count

    return loop


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--runs", type=int, default=3, help="runs per case")
    parser.add_argument("--seconds", type=float, default=1.0, help="length of one run [s]")
    parser.add_argument("--profile", action="store_true", help="cProfile parse+feed")
    args = parser.parse_args(argv)

    rng = random.Random(20251214)
    quat_data = payloads(rng, rotmat=False)
    rotmat_data = payloads(rng, rotmat=True)
    parsed = [s for s in map(parse_raw, quat_data) if isinstance(s, Sample)]
    assert len(parsed) == len(quat_data), "every benchmark payload must be accepted"
    assert all(isinstance(parse_raw(p), Sample) for p in rotmat_data)

    print("tracker-homing core benchmark (homed and zeroed tracker, one thread)")
    print(f"  cpu:    {cpu_model()}")
    print(f"  python: {platform.python_implementation()} {platform.python_version()}")
    print(f"  numpy:  {np.__version__}, orjson: {orjson.__version__}")
    print(f"  runs:   {args.runs} x {args.seconds:g} s per case, {PAYLOADS} distinct payloads")
    print(f"  sample: {len(quat_data[0])} bytes, e.g. {quat_data[0].decode()}")
    print()

    cases: list[tuple[str, Callable[[], Callable[[int], int]]]] = [
        ("parse+feed (quaternion)", lambda: parse_and_feed(homed_and_zeroed_tracker(), quat_data)),
        ("parse+feed (rotmat)", lambda: parse_and_feed(homed_and_zeroed_tracker(), rotmat_data)),
        ("feed", lambda: feed_only(homed_and_zeroed_tracker(), parsed)),
        ("parse (quaternion)", lambda: parse_only(quat_data)),
    ]
    headline = 0.0
    print(f"  {'case':<26}{'best':>14}{'median':>14}   [samples/s]")
    for name, make in cases:
        loop = make()
        loop(CHECK_EVERY)  # warm up
        rates = [rate(loop, args.seconds) for _ in range(args.runs)]
        best, median = max(rates), statistics.median(rates)
        if name == "parse+feed (quaternion)":
            headline = median
        print(f"  {name:<26}{best:>14,.0f}{median:>14,.0f}")
    print()
    verdict = "meets" if headline >= TARGET else "MISSES"
    print(
        f"core (parse_raw + feed, quaternion samples): median {headline:,.0f} samples/s, "
        f"{verdict} the target of {TARGET:,} samples/s; "
        f"{1e6 / headline:.2f} us per sample"
    )

    if args.profile:
        loop = parse_and_feed(homed_and_zeroed_tracker(), quat_data)
        profiler = cProfile.Profile()
        profiler.enable()
        loop(200_000)
        profiler.disable()
        print()
        pstats.Stats(profiler, stream=sys.stdout).sort_stats("tottime").print_stats(15)
    return 0


if __name__ == "__main__":
    sys.exit(main())
