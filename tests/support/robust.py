"""Shared parts of the robustness suite (tests/test_robust_*.py) and of ``bench/soak.py``.

- :class:`PoseChecker` subscribes to homed poses and checks every one as it arrives
  (finite, unit quaternion with w >= 0, orthonormal rotmat agreeing with it and with
  ``zyx_deg``; scipy is the reference).
- :class:`RawStreamer` publishes raw samples of a settable pose at a fixed rate with
  increasing ``seq`` (congestion control BLOCK: none is dropped on the way).
- :class:`KillLoop` runs the SIGKILL-during-saves rounds against a real service process.
- :class:`NamespacedService` runs the service inside a private mount namespace (read-only
  bind mount or a full tmpfs) for the disk tests.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import zenoh
from scipy.spatial.transform import Rotation

from tracker_homing.contract.calibration import Calibration
from tracker_homing.io.calibration_store import load_calibration

from .service import ServiceProcess
from .sessions import get_json, wait_until

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # (w, x, y, z)
IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)
JSON = zenoh.Encoding.APPLICATION_JSON

UNIT_TOLERANCE = 1e-9
"""|q| = 1 and R Rᵀ = I within this, for every published pose."""


def raw_payload(
    position: Sequence[float], orientation: Quat = IDENTITY, seq: int | None = None
) -> bytes:
    """A valid raw sample (contract §5): position p_b [m], orientation q_b,tr (w, x, y, z)."""
    w, x, y, z = orientation
    doc: dict[str, Any] = {
        "position": {"x": position[0], "y": position[1], "z": position[2]},
        "orientation": {"x": x, "y": y, "z": z, "w": w},
    }
    if seq is not None:
        doc["seq"] = seq
    return orjson.dumps(doc)


# ---------------------------------------------------------------------- homed poses
def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def pose_problem(doc: object) -> str | None:
    """Why a homed-pose document breaks the contract, or None when it is sound."""
    if not isinstance(doc, dict):
        return "not a JSON object"
    try:
        p = [doc["position"][k] for k in "xyz"]
        q = [doc["orientation"][k] for k in "wxyz"]
        r = doc["rotmat"]
        zyx = doc["zyx_deg"]
    except (KeyError, TypeError):
        return "missing position/orientation/rotmat/zyx_deg"
    if not (isinstance(r, list) and len(r) == 3 and all(isinstance(row, list) for row in r)):
        return "rotmat is not 3x3"
    if any(len(row) != 3 for row in r) or not (isinstance(zyx, list) and len(zyx) == 3):
        return "rotmat is not 3x3 or zyx_deg not 3 numbers"
    numbers = [*p, *q, *(v for row in r for v in row), *zyx]
    if not all(_is_number(v) for v in numbers):
        return f"a number is not finite (or not a number): {numbers}"
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        return f"|q| = {norm!r}"
    if q[0] < 0.0:
        return f"w < 0: {q}"
    m = np.array(r, dtype=float)
    if np.abs(m @ m.T - np.eye(3)).max() > UNIT_TOLERANCE or np.linalg.det(m) < 0.0:
        return f"rotmat is not a rotation: {r}"
    reference = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    if np.abs(reference - m).max() > 1e-9:
        return "rotmat disagrees with the quaternion"
    gamma, beta, alpha = zyx
    euler = Rotation.from_euler("ZYX", [gamma, beta, alpha], degrees=True).as_matrix()
    if np.abs(euler - m).max() > 1e-6 or not -90.0 <= beta <= 90.0:
        return f"zyx_deg {zyx} disagrees with rotmat"
    for key in ("home_done", "zero_done", "waiting_for_avg"):
        if type(doc.get(key)) is not bool:
            return f"{key} is not a boolean"
    if doc.get("frame") not in ("raw", "homed") or doc["frame"] != (
        "homed" if doc["home_done"] else "raw"
    ):
        return f"frame {doc.get('frame')!r} does not match home_done"
    return None


_SOUND_POSE = {
    "position": {"x": 0.0, "y": 0.0, "z": 0.0},
    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    "rotmat": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    "zyx_deg": [0.0, 0.0, 0.0],
    "frame": "raw",
    "home_done": False,
    "zero_done": False,
    "waiting_for_avg": False,
}


@dataclass
class _Seen:
    count: int = 0
    seqs: list[int] = field(default_factory=list)
    seq_set: set[int] = field(default_factory=set)
    max_seq: int = -1


class PoseChecker:
    """Checks every homed pose published on ``key`` (wildcards allowed) as it arrives.

    The callback only parses, checks and records; :attr:`bad` keeps the first 20 faults
    (payload, problem). ``keep_seqs`` records each tracker's ``seq`` values in order.
    """

    def __init__(self, session: zenoh.Session, key: str, *, keep_seqs: bool = False) -> None:
        self.key = key
        self.keep_seqs = keep_seqs
        self.bad: list[tuple[bytes, str]] = []
        self.bad_count = 0
        self._seen: dict[str, _Seen] = {}
        self._cond = threading.Condition()
        assert pose_problem(_SOUND_POSE) is None  # warm scipy up before samples arrive
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            doc = orjson.loads(payload)
            problem = pose_problem(doc)
        except Exception as exc:  # not JSON at all, or a check that could not run
            doc, problem = None, f"{type(exc).__name__}: {exc}"
        tracker = str(sample.key_expr).split("/")[-2]
        with self._cond:
            seen = self._seen.setdefault(tracker, _Seen())
            seen.count += 1
            if self.keep_seqs and isinstance(doc, dict) and type(doc.get("seq")) is int:
                seen.seqs.append(doc["seq"])
                seen.seq_set.add(doc["seq"])
                seen.max_seq = max(seen.max_seq, doc["seq"])
            if problem is not None:
                self.bad_count += 1
                if len(self.bad) < 20:
                    self.bad.append((payload[:400], problem))
            self._cond.notify_all()

    def count(self, tracker: str = "vive1") -> int:
        """Poses of ``tracker`` received so far."""
        with self._cond:
            seen = self._seen.get(tracker)
            return 0 if seen is None else seen.count

    def seqs(self, tracker: str = "vive1") -> list[int]:
        """The ``seq`` of each pose of ``tracker`` received so far, in arrival order."""
        with self._cond:
            seen = self._seen.get(tracker)
            return [] if seen is None else list(seen.seqs)

    def wait_count(self, count: int, tracker: str = "vive1", timeout_s: float = 10.0) -> int:
        """Wait until ``count`` poses of ``tracker`` have arrived; return the count."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._count(tracker) >= count, timeout_s):
                raise AssertionError(
                    f"timed out after {timeout_s:g} s waiting for {count} homed poses of "
                    f"{tracker}: got {self._count(tracker)}"
                )
            return self._count(tracker)

    def wait_seq(self, seq: int, tracker: str = "vive1", timeout_s: float = 10.0) -> None:
        """Wait for the pose of ``tracker`` with this ``seq`` (``keep_seqs`` only)."""
        assert self.keep_seqs

        def found() -> bool:
            seen = self._seen.get(tracker)
            return seen is not None and seq in seen.seq_set

        with self._cond:
            if not self._cond.wait_for(found, timeout_s):
                raise AssertionError(
                    f"no homed pose of {tracker} with seq {seq} in {timeout_s:g} s"
                )

    def wait_seq_at_least(self, seq: int, tracker: str = "vive1", timeout_s: float = 10.0) -> int:
        """Wait for a pose of ``tracker`` with ``seq >= seq`` (``keep_seqs`` only); its seq."""
        assert self.keep_seqs

        def found() -> int | None:
            seen = self._seen.get(tracker)
            if seen is None or not seen.seqs or seen.max_seq < seq:
                return None
            return next(s for s in reversed(seen.seqs) if s >= seq)

        with self._cond:
            if not self._cond.wait_for(lambda: found() is not None, timeout_s):
                raise AssertionError(
                    f"no homed pose of {tracker} with seq >= {seq} within {timeout_s:g} s"
                )
            result = found()
            assert result is not None
            return result

    def _count(self, tracker: str) -> int:
        seen = self._seen.get(tracker)
        return 0 if seen is None else seen.count

    def assert_all_sound(self) -> None:
        """Fail with the first faulty poses if any pose broke the contract."""
        with self._cond:
            assert not self.bad, f"{self.bad_count} bad homed poses, first ones: {self.bad}"

    def close(self) -> None:
        """Undeclare the subscriber."""
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()


# ---------------------------------------------------------------------- raw stream
PoseFunction = Callable[[int, float], tuple[Vec3, Quat]]
"""(seq, time since start [s]) -> (p_b [m], q_b,tr)."""


class RawStreamer:
    """Publishes raw samples on ``{prefix}/{tracker}/raw`` at ``rate_hz`` from a thread.

    The pose comes from :meth:`set_pose` (fixed) or ``pose_fn(seq, t)``; ``seq`` counts
    up from 0 across pauses. :attr:`sent` is the number published; :meth:`pause` returns
    once no further sample will be sent (so ``sent - 1`` is the last seq).
    """

    def __init__(
        self,
        session: zenoh.Session,
        tracker: str = "vive1",
        *,
        prefix: str = "tracker",
        rate_hz: float = 200.0,
        pose_fn: PoseFunction | None = None,
    ) -> None:
        self.period_s = 1.0 / rate_hz
        self.pose_fn = pose_fn
        self._pose: tuple[Vec3, Quat] = ((0.0, 0.0, 0.0), IDENTITY)
        self._publisher = session.declare_publisher(
            f"{prefix}/{tracker}/raw",
            encoding=JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        self._lock = threading.Lock()
        self._running = threading.Event()
        self._stop = threading.Event()
        self._seq = 0
        self._started = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="raw-streamer", daemon=True)
        self._thread.start()

    @property
    def sent(self) -> int:
        """Samples published so far."""
        with self._lock:
            return self._seq

    def set_pose(self, position: Vec3, orientation: Quat = IDENTITY) -> int:
        """Stream this pose from now on; returns the first seq that carries it."""
        with self._lock:
            self._pose = (position, orientation)
            return self._seq

    def resume(self) -> None:
        """Start (or restart) publishing."""
        self._running.set()

    def pause(self) -> int:
        """Stop publishing; returns the number of samples sent (the next seq)."""
        self._running.clear()
        with self._lock:  # a sample being sent finishes before this returns
            return self._seq

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            if not self._running.wait(0.05):
                next_at = time.monotonic()
                continue
            with self._lock:
                if not self._running.is_set():
                    continue
                seq = self._seq
                if self.pose_fn is not None:
                    position, orientation = self.pose_fn(seq, time.monotonic() - self._started)
                else:
                    position, orientation = self._pose
                try:
                    self._publisher.put(raw_payload(position, orientation, seq))
                except zenoh.ZError:
                    if self._stop.is_set():
                        return
                    raise
                self._seq = seq + 1
            next_at += self.period_s
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # pacing, not synchronisation
            elif delay < -0.25:
                next_at = time.monotonic()  # far behind (a loaded box): do not burst

    def close(self) -> None:
        """Stop the thread and undeclare the publisher."""
        self._running.clear()
        self._stop.set()
        self._thread.join(5.0)
        with contextlib.suppress(zenoh.ZError):
            self._publisher.undeclare()


# ---------------------------------------------------------------------- queries
def status(session: zenoh.Session, tracker: str = "vive1", timeout_s: float = 5.0) -> Any:
    """The one status reply of ``tracker`` (asserts there is exactly one, ok)."""
    replies = get_json(session, f"tracker/{tracker}/status", timeout_s=timeout_s)
    assert len(replies) == 1 and replies[0][0], replies
    return replies[0][1]


def command(
    session: zenoh.Session,
    name: str,
    params: str = "",
    tracker: str = "vive1",
    timeout_s: float = 15.0,
) -> tuple[bool, Any]:
    """``get`` on ``cmd/<name>[?params]``: the single (ok, reply JSON)."""
    key = f"tracker/{tracker}/cmd/{name}" + (f"?{params}" if params else "")
    replies = get_json(session, key, timeout_s=timeout_s)
    assert len(replies) == 1, f"{key}: expected one reply, got {replies!r}"
    return replies[0]


def wait_log_count(
    service: ServiceProcess, text: str, count: int, start: int, timeout_s: float
) -> int:
    """Wait until ``count`` stderr lines from index ``start`` contain ``text``; the count."""

    def seen() -> int:
        n = sum(text in line for line in service.lines[start:])
        if service.proc is not None and service.proc.poll() is not None and n < count:
            raise AssertionError("service exited; stderr:\n" + "\n".join(service.lines[-30:]))
        return n if n >= count else 0

    return wait_until(seen, timeout_s, 0.002, f"{count} log lines with {text!r}")


def assert_no_tracebacks(service: ServiceProcess) -> None:
    """The service logged no exception (a handler that caught something unexpected)."""
    bad = [line for line in service.lines if "Traceback" in line or "internal error" in line]
    assert not bad, "\n".join(service.lines[-60:])


# ---------------------------------------------------------------------- kill loop
KILL_STEP_M = 1e-4
"""Raw sample i of the kill loop sits at x = i * KILL_STEP_M [m] (so a zero tells which)."""


def kill_sample_pose(i: int) -> tuple[Vec3, Quat]:
    """The pose of the kill loop's raw sample ``i`` in F_b: unique position, turning about z."""
    half = 0.5 * (0.3 + 1e-4 * (i % 10_000))
    return (i * KILL_STEP_M, 0.25, -0.5), (math.cos(half), 0.0, 0.0, math.sin(half))


def kill_index_of(calibration: Calibration) -> int:
    """Which raw sample a saved calibration was zeroed on; asserts it is exactly that file."""
    zero = calibration.zero
    assert calibration.homing is None and zero is not None, calibration
    i = round(zero.position.x / KILL_STEP_M)
    (px, py, pz), q = kill_sample_pose(i)
    assert (zero.position.x, zero.position.y, zero.position.z) == (px, py, pz), zero
    got = zero.orientation
    expected = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    actual = Rotation.from_quat([got.x, got.y, got.z, got.w]).as_matrix()
    assert np.abs(actual - expected).max() < 1e-9, (zero, q)
    assert zero.frame == "raw" and zero.samples == 1, zero
    assert zero.spread_mm == 0.0 and zero.spread_deg < 1e-6, zero
    return i


@dataclass
class KillFigures:
    """What a kill loop did."""

    kills: int = 0
    saves_logged: int = 0
    mid_save: int = 0
    """Kills that left a temporary file (the kill landed inside a save)."""
    unreported_new: int = 0
    """Kills after which the file was newer than the last save the service reported."""
    start_s: list[float] = field(default_factory=list)
    elapsed_s: float = 0.0


KILL_DEADLINE_S = 120.0
"""How long :class:`KillLoop` waits for any one event (a start, a status reply, a logged
save, an exit): a deadline for a hang, never a pause, so it is generous; on a 2-core
machine loaded by other suites a start alone took more than 20 s."""


class KillLoop:
    """SIGKILL a real service during real calibration saves, round after round.

    The service (client mode, ``--avg-samples 1``) gets a raw stream whose sample ``i``
    sits at :func:`kill_sample_pose` and a ``zero`` put after every sample, so each
    zero is one save of a file that names its sample. Each round starts the service on
    the file the previous kill left, checks that it loaded it (status flags and the
    calibration query equal the file), waits for 1-3 new saves in the log, waits a random
    0-3 ms (the kill moment, not a synchronisation), SIGKILLs it, then checks the file:
    it loads and is the calibration of a sample at or after the last save the service
    reported on ``status`` (never older), at or before the last sample sent, newer than
    the file the round started with.
    """

    def __init__(
        self,
        session: zenoh.Session,
        router_endpoint: str,
        folder: Path,
        *,
        seed: int,
        rate_hz: float = 1000.0,
    ) -> None:
        self.session = session
        self.router_endpoint = router_endpoint
        self.folder = folder
        self.path = folder / "vive1.json"
        self.rng = random.Random(seed)
        self.figures = KillFigures()
        self._reported = -1  # highest raw index the service reported zeroed on (status)
        self._reported_lock = threading.Lock()
        self._status_sub = session.declare_subscriber("tracker/vive1/status", self._on_status)
        self._raw = session.declare_publisher(
            "tracker/vive1/raw", encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._zero = session.declare_publisher("tracker/vive1/cmd/zero", encoding=JSON)
        self._period_s = 1.0 / rate_hz
        self._sent = 0
        self._sent_lock = threading.Lock()
        self._stop = threading.Event()
        self._flowing = threading.Event()
        self._driver = threading.Thread(target=self._drive, name="kill-driver", daemon=True)
        self._driver.start()

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            doc = orjson.loads(sample.payload.to_bytes())
            result = doc.get("last_result") or {}
            if result.get("command") == "zero" and result.get("ok"):
                i = round(result["p0"]["x"] / KILL_STEP_M)
                with self._reported_lock:
                    self._reported = max(self._reported, i)
        except Exception:
            pass

    def _drive(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            if not self._flowing.wait(0.05):
                next_at = time.monotonic()
                continue
            with self._sent_lock:
                i = self._sent
                position, orientation = kill_sample_pose(i)
                self._raw.put(raw_payload(position, orientation, i))
                self._sent = i + 1
            self._zero.put(b"true")
            next_at += self._period_s
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # pacing
            elif delay < -0.25:
                next_at = time.monotonic()

    def flow(self, on: bool) -> None:
        """Start or stop the raw stream and its zero puts (stopped: returns once quiet)."""
        if on:
            self._flowing.set()
            return
        self._flowing.clear()
        with self._sent_lock:
            pass

    @property
    def reported(self) -> int:
        with self._reported_lock:
            return self._reported

    def service(self) -> ServiceProcess:
        """A client-mode service on the router, saving to ``folder``."""
        args = ["--mode", "client", "--connect", self.router_endpoint, "--avg-samples", "1"]
        return ServiceProcess(self.folder, [*args, "--loss-timeout-s", "5"], listen=False)

    def check_loaded(self, expected: int | None) -> None:
        """The running service serves the file of sample ``expected`` (None: no file)."""
        doc = wait_until(
            lambda: next(iter(get_json(self.session, "tracker/vive1/status", timeout_s=2)), None),
            KILL_DEADLINE_S,
            0.01,
            "a status reply from the restarted service",
        )
        assert doc is not None
        ok, state = doc
        assert ok and state["home_done"] is False, state
        assert state["zero_done"] is (expected is not None), state
        assert state["last_error"] is None, state  # the file loaded without complaint
        if expected is None:
            return
        replies = get_json(self.session, "tracker/vive1/calibration", timeout_s=5)
        assert len(replies) == 1 and replies[0][0], replies
        on_disk = load_calibration(self.path, "vive1")
        assert replies[0][1] == on_disk.model_dump(mode="json")
        assert kill_index_of(on_disk) == expected

    def file_index(self) -> int | None:
        """The raw index of the file on disk (None when there is none); checks it exactly."""
        if not self.path.exists():
            return None
        return kill_index_of(load_calibration(self.path, "vive1"))

    def round(self) -> None:
        """One start, 1-3 saves, one SIGKILL, and the checks of the file it left."""
        figures = self.figures
        before = self.file_index()
        started = time.monotonic()
        service = self.service()
        service.start(KILL_DEADLINE_S)
        try:
            self.check_loaded(before)  # before the stream flows again: the state as loaded
            figures.start_s.append(time.monotonic() - started)
            mark = service.log_mark()
            self.flow(True)
            wanted = self.rng.randint(1, 3)
            wait_log_count(service, "calibration saved", wanted, mark, KILL_DEADLINE_S)
            time.sleep(self.rng.uniform(0.0, 0.003))  # the kill moment, not a synchronisation
        finally:
            assert service.proc is not None
            service.proc.send_signal(signal.SIGKILL)
            service.proc.wait(KILL_DEADLINE_S)
            self.flow(False)
        assert service.proc.returncode == -signal.SIGKILL, service.proc.returncode
        with self._sent_lock:
            sent = self._sent
        figures.kills += 1
        figures.saves_logged += sum("calibration saved" in line for line in service.lines[mark:])
        names = os.listdir(self.folder)
        assert not any(".invalid-" in name for name in names), names
        figures.mid_save += any(name.endswith(".tmp") for name in names)
        after = self.file_index()
        assert after is not None, "no calibration file after a kill that followed saves"
        reported = self.reported
        assert after >= reported, (after, reported)  # never older than a reported save
        assert after < sent, (after, sent)
        assert before is None or after > before, (after, before)  # a save was logged
        figures.unreported_new += after > reported

    def final_check(self) -> None:
        """A last restart loads the last file; its saves remove the stale temp files, also
        those whose PID now runs another process (planted: this test's own PID, with a start
        time that is not its own, as a killed save leaves once the PIDs wrap). Checked once
        the service has stopped cleanly, so that a save still in flight (a temp file of the
        running service) cannot be taken for a stale one."""
        before = self.file_index()
        pid = os.getpid()
        stat_line = Path(f"/proc/{pid}/stat").read_text()
        start = int(stat_line[stat_line.rindex(")") + 2 :].split()[19])  # proc(5) field 22
        for name in (self.path.name, f"{self.path.name}.bak", "write-probe"):
            (self.folder / f".{name}.{pid}.{start - 1}.0badc0de.tmp").write_bytes(b"{partial")
        with self.service().start(KILL_DEADLINE_S) as service:
            self.check_loaded(before)
            mark = service.log_mark()
            self.flow(True)
            wait_log_count(service, "calibration saved", 1, mark, KILL_DEADLINE_S)
            self.flow(False)
            code = service.stop(timeout_s=KILL_DEADLINE_S)
        names = sorted(os.listdir(self.folder))
        log = "\n".join(service.lines[-20:])
        assert code == 0, (code, log)
        # the file, its backup and its history, and no temporary file of any of them
        assert names == ["vive1.json", "vive1.json.bak", "vive1.json.history.jsonl"], (names, log)
        self.file_index()
        kill_index_of(load_calibration(self.folder / "vive1.json.bak", "vive1"))

    def close(self) -> None:
        """Stop the driver; undeclare."""
        self._stop.set()
        self._driver.join(5.0)
        with contextlib.suppress(zenoh.ZError):
            self._status_sub.undeclare()
        with contextlib.suppress(zenoh.ZError):
            self._raw.undeclare()
        with contextlib.suppress(zenoh.ZError):
            self._zero.undeclare()


class WrappedService(ServiceProcess):
    """The service started through a command prefix and/or a ``sh -c`` script.

    ``script`` runs as ``sh -c SCRIPT sh FOLDER SERVE-COMMAND...`` and must end with
    ``exec "$@"`` after shifting FOLDER away; every ``exec`` keeps the process id, so
    :attr:`proc` is the service itself (``/proc/PID/root`` shows its mounts).
    """

    def __init__(
        self,
        folder: Path,
        args: Sequence[str] = (),
        *,
        prefix: Sequence[str] = (),
        script: str | None = None,
    ) -> None:
        super().__init__(folder, args)
        self.prefix = list(prefix)
        self.script = script

    def command_line(self) -> list[str]:
        inner = super().command_line()
        if self.script is not None:
            inner = ["sh", "-c", self.script, "sh", str(self.folder), *inner]
        return [*self.prefix, *inner]

    def view(self, path: Path) -> Path:
        """``path`` as the service sees it (through its mount namespace)."""
        assert self.proc is not None
        return Path(f"/proc/{self.proc.pid}/root") / path.relative_to("/")


def json_equal(a: Any, b: Any) -> bool:
    """Equal after a JSON round trip (tuples vs lists)."""
    return bool(json.loads(json.dumps(a)) == json.loads(json.dumps(b)))
