"""`tracker-homing serve` as a real subprocess for tests, and the CLI as a subprocess."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import zenoh
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from tracker_homing.contract.keys import TrackerKeys
from tracker_homing.sim.simulator import SimulatedTracker, sample_to_json

from .processes import LoggedProcess, started
from .sessions import Collector, free_port, get_json, open_session

READY_LINE = " under "  # "serving vive1 under tracker/": every queryable declared
CLI = [sys.executable, "-m", "tracker_homing.cli"]


class ServiceProcess:
    """A running `tracker-homing serve`; stderr is collected, the ready line awaited.

    ``args`` are extra serve options; by default the service is a peer listening on
    a free loopback port, with its calibration under ``folder``, and publishes ``homed``
    with congestion control BLOCK, so that tests which count poses see every one (the
    production default DROP may drop under load; ``args`` may say otherwise). :meth:`start` may be
    called again after :meth:`stop` (a restart on the same port).
    """

    def __init__(
        self,
        folder: Path,
        args: Sequence[str] = (),
        *,
        port: int | None = None,
        listen: bool = True,
        env: dict[str, str] | None = None,
    ) -> None:
        self.folder = folder
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.args = list(args)
        self.listen = listen
        self.env = env
        self.process: LoggedProcess | None = None

    @property
    def proc(self) -> subprocess.Popen[str] | None:
        """The running (or last) process."""
        return None if self.process is None else self.process.proc

    @property
    def lines(self) -> list[str]:
        """The stderr lines of the running (or last) process."""
        return [] if self.process is None else self.process.lines

    def command_line(self) -> list[str]:
        """The serve command run."""
        cmd = [*CLI, "serve", "--calibration-path", str(self.folder / "{id}.json")]
        cmd += ["--homed-congestion", "block"]
        if self.listen:
            cmd += ["--listen", self.endpoint]
        return cmd + self.args

    def start(self, timeout_s: float = 20.0) -> ServiceProcess:
        """Starts the process and waits for its ready line, ``timeout_s`` of the process's own
        time (its waits for a CPU on a loaded machine not counted, see
        :meth:`LoggedProcess.wait_for_match`); a process that is not ready in time is stopped
        (never left running after the test)."""
        process = self.launch()
        try:
            process.wait_for_log(READY_LINE, timeout_s, own_time=True)
        except BaseException:
            process.stop(signal.SIGKILL)
            raise
        return self

    def launch(self) -> LoggedProcess:
        """Starts the process without waiting for it to be ready."""
        self.process = LoggedProcess(self.command_line(), env={**os.environ, **(self.env or {})})
        return self.process

    def wait_for_log(self, text: str, timeout_s: float = 10.0, start: int = 0) -> str:
        """The first stderr line from index ``start`` on that contains ``text``."""
        assert self.process is not None
        return self.process.wait_for_log(text, timeout_s, start)

    def log_mark(self) -> int:
        """Index of the next stderr line (for ``wait_for_log(start=...)``)."""
        assert self.process is not None
        return self.process.log_mark()

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Sends ``sig`` and waits for the exit code (SIGKILL after the timeout)."""
        assert self.process is not None
        return self.process.stop(sig, timeout_s)

    def kill(self) -> None:
        """SIGKILL, as a crash."""
        self.stop(signal.SIGKILL)

    def __enter__(self) -> ServiceProcess:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None:
            self.stop()


def run_cli(
    *args: str, timeout_s: float = 60.0, env: dict[str, str] | None = None
) -> tuple[int, Any, str]:
    """Runs a `tracker-homing` client command: (exit code, stdout JSON or text, stderr)."""
    done = subprocess.run(
        [*CLI, *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env={**os.environ, **(env or {})},
        check=False,
    )
    try:
        out: Any = json.loads(done.stdout) if done.stdout.strip() else None
    except json.JSONDecodeError:
        out = done.stdout
    return done.returncode, out, done.stderr


def start_cli(*args: str) -> subprocess.Popen[str]:
    """Starts a `tracker-homing` client command without waiting (e.g. a teach held open)."""
    return started(
        subprocess.Popen(
            [*CLI, *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    )


def finish_cli(proc: subprocess.Popen[str], timeout_s: float = 30.0) -> tuple[int, Any, str]:
    """Waits for a :func:`start_cli` command: (exit code, stdout JSON or text, stderr)."""
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate(timeout=5.0)
        raise AssertionError(
            f"CLI still running after {timeout_s:g} s; stderr:\n{stderr}"
        ) from None
    try:
        out: Any = json.loads(stdout) if stdout.strip() else None
    except json.JSONDecodeError:
        out = stdout
    return proc.returncode, out, stderr


def rss_bytes(pid: int) -> int:
    """Resident set size of process ``pid`` (VmRSS of /proc/PID/status) [bytes]."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            value, unit = line.split()[1:3]
            assert unit == "kB", line
            return int(value) * 1024
    raise AssertionError(f"no VmRSS for pid {pid}")


# ---------------------------------------------------------------------- a served cell
Vec3 = tuple[float, float, float]
FloatArray = NDArray[np.float64]
Quat = tuple[float, float, float, float]

# Three teach points in F_c [m] (P1 the origin, P2 on +X_c, P3 on the +Y_c side) and the
# tracker orientation R_c,tr held at each (w, x, y, z): any orientation works for homing.
TEACH_POINTS: tuple[Vec3, Vec3, Vec3] = ((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (0.2, 0.4, 0.0))
TEACH_ROTATIONS: tuple[Quat, Quat, Quat] = (
    (0.9238795325112867, 0.0, 0.0, 0.3826834323650898),  # 45 deg about z
    (0.9659258262890683, 0.2588190451025208, 0.0, 0.0),  # 30 deg about x
    (0.8660254037844387, 0.0, 0.5, 0.0),  # 60 deg about y
)
SIM_RATE_HZ = 500.0


def loads(payload: bytes) -> Any:
    """JSON payload (orjson: quick enough for predicates that run under a collector's lock)."""
    return orjson.loads(payload)


def gather(
    collector: Collector,
    keep: Callable[[Any], bool],
    count: int,
    *,
    start: int = 0,
    timeout_s: float = 15.0,
    what: str = "samples",
) -> list[Any]:
    """The first ``count`` JSON payloads (from ``start``) that ``keep`` accepts."""
    got: list[Any] = []

    def predicate(item: Any) -> bool:
        doc = loads(item.payload)
        if keep(doc):
            got.append(doc)
        return len(got) >= count

    collector.wait_for_match(predicate, timeout_s, start=start, what=f"{count} {what}")
    return got[:count]


class Cell:
    """A served cell: the service subprocess, the test's session on ``connect``, simulators.

    One :class:`SimulatedTracker` per tracker (publishing at ``rate_hz`` on the test's
    session, seeds ``seed``, ``seed + 1``, ..., carrying the tool ``tip_offset_m``) and
    collectors on each tracker's ``homed`` and ``status``. Create it with :func:`served` or
    :func:`open_cell`.
    """

    def __init__(
        self,
        service: ServiceProcess,
        session: zenoh.Session,
        connect: str,
        trackers: Sequence[str],
        *,
        prefix: str = "tracker",
        rate_hz: float = SIM_RATE_HZ,
        noise_mm: float = 0.3,
        noise_deg: float = 0.05,
        seed: int = 1,
        tip_offset_m: Vec3 | None = None,
    ) -> None:
        self.service = service
        self.session = session
        self.connect = connect
        self.prefix = prefix
        self.trackers = list(trackers)
        self.homed = {t: Collector(session, TrackerKeys(prefix, t).homed) for t in trackers}
        self.statuses = {t: Collector(session, TrackerKeys(prefix, t).status) for t in trackers}
        self.sims = {
            t: SimulatedTracker(
                session,
                t,
                prefix=prefix,
                rate_hz=rate_hz,
                noise_mm=noise_mm,
                noise_deg=noise_deg,
                seed=seed + i,
                tip_offset_m=tip_offset_m,
            )
            for i, t in enumerate(trackers)
        }
        self._raw: dict[str, zenoh.Publisher] = {}

    @property
    def sim(self) -> SimulatedTracker:
        """The first tracker's simulator."""
        return self.sims[self.trackers[0]]

    def start(self, timeout_s: float = 15.0) -> Cell:
        """Starts the simulators; returns once a homed pose of every tracker has arrived."""
        for sim in self.sims.values():
            sim.start()
        for tracker in self.trackers:
            self.homed[tracker].wait_for(1, timeout_s)
        return self

    def close(self) -> None:
        """Stops the simulators and undeclares everything (the session stays open)."""
        for sim in self.sims.values():
            sim.stop()
        for collector in [*self.homed.values(), *self.statuses.values()]:
            collector.close()
        for publisher in self._raw.values():
            with contextlib.suppress(zenoh.ZError):
                publisher.undeclare()

    def _tracker(self, tracker: str | None) -> str:
        return self.trackers[0] if tracker is None else tracker

    def keys(self, tracker: str | None = None) -> TrackerKeys:
        """Key expressions of ``tracker`` (default the first)."""
        return TrackerKeys(self.prefix, self._tracker(tracker))

    # --- queries and the CLI ----------------------------------------------------------

    def get(self, selector: str, timeout_s: float = 15.0) -> tuple[bool, Any]:
        """The single reply to one query (never repeated: commands are not idempotent)."""
        replies = get_json(self.session, selector, timeout_s=timeout_s)
        assert len(replies) == 1, f"{selector}: expected one reply, got {replies!r}"
        return replies[0]

    def command(
        self, name: str, params: str = "", tracker: str | None = None, timeout_s: float = 15.0
    ) -> tuple[bool, Any]:
        """``get`` on ``cmd/<name>[?params]``: (ok, reply JSON)."""
        key = self.keys(tracker).cmd(name)
        return self.get(f"{key}?{params}" if params else key, timeout_s)

    def status(self, tracker: str | None = None) -> dict[str, Any]:
        """The status document (a query)."""
        ok, doc = self.get(self.keys(tracker).status, 5.0)
        assert ok, doc
        assert isinstance(doc, dict)
        return doc

    def calibration(self, tracker: str | None = None) -> dict[str, Any]:
        """The calibration in force (a query)."""
        ok, doc = self.get(self.keys(tracker).calibration, 5.0)
        assert ok, doc
        assert isinstance(doc, dict)
        return doc

    def cli_args(self, command: str, *extra: str, tracker: str | None = None) -> list[str]:
        """Arguments of a client command against this cell."""
        return [command, "--tracker", self._tracker(tracker), "--connect", self.connect, *extra]

    def cli(self, command: str, *extra: str, tracker: str | None = None) -> tuple[int, Any, str]:
        """Runs a client command: (exit code, stdout JSON, stderr)."""
        return run_cli(*self.cli_args(command, *extra, tracker=tracker))

    def start_cli(
        self, command: str, *extra: str, tracker: str | None = None
    ) -> subprocess.Popen[str]:
        """Starts a client command without waiting for it (see :func:`finish_cli`)."""
        return start_cli(*self.cli_args(command, *extra, tracker=tracker))

    # --- status and homed poses -------------------------------------------------------

    def wait_status(
        self,
        predicate: Callable[[dict[str, Any]], bool],
        tracker: str | None = None,
        *,
        start: int = 0,
        timeout_s: float = 15.0,
        what: str = "a matching status",
    ) -> dict[str, Any]:
        """The first published status (from ``start``) that ``predicate`` accepts."""
        collector = self.statuses[self._tracker(tracker)]
        item = collector.wait_for_match(
            lambda r: predicate(loads(r.payload)), timeout_s, start=start, what=what
        )
        doc: dict[str, Any] = loads(item.payload)
        return doc

    def wait_pending(
        self, tracker: str | None = None, *, start: int = 0, timeout_s: float = 15.0
    ) -> dict[str, Any]:
        """The first status (from ``start``) with an averaging in progress."""
        return self.wait_status(
            lambda d: d["pending"] is not None,
            tracker,
            start=start,
            timeout_s=timeout_s,
            what="a pending teach/zero",
        )

    def homed_after(
        self, count: int, first_seq: int, tracker: str | None = None, timeout_s: float = 15.0
    ) -> list[dict[str, Any]]:
        """``count`` homed poses of samples with ``seq >= first_seq``."""
        return gather(
            self.homed[self._tracker(tracker)],
            lambda d: d["seq"] >= first_seq,
            count,
            timeout_s=timeout_s,
            what=f"homed poses from seq {first_seq}",
        )

    def move(
        self,
        position_c: Sequence[float],
        rotation_c: Quat = (1.0, 0.0, 0.0, 0.0),
        tracker: str | None = None,
    ) -> int:
        """Moves the (running) simulator; returns once the service has processed a sample of the
        new pose, so every later window sees only it. Returns the first seq of the new pose."""
        tracker = self._tracker(tracker)
        sim = self.sims[tracker]
        sim.move_to(position_c, rotation_c)
        first = sim.samples_sent
        self.homed_after(1, first, tracker)
        return first

    def teach_at(
        self,
        position_c: Sequence[float],
        rotation_c: Quat = (1.0, 0.0, 0.0, 0.0),
        tracker: str | None = None,
        params: str = "",
    ) -> dict[str, Any]:
        """Moves there and teaches (a Zenoh get); asserts an ok reply and returns it."""
        self.move(position_c, rotation_c, tracker)
        ok, doc = self.command("teach", params, tracker)
        assert ok, doc
        assert isinstance(doc, dict)
        return doc

    def home(self, tracker: str | None = None) -> list[dict[str, Any]]:
        """Teaches TEACH_POINTS with TEACH_ROTATIONS; returns the three replies."""
        replies = [
            self.teach_at(p, q, tracker) for p, q in zip(TEACH_POINTS, TEACH_ROTATIONS, strict=True)
        ]
        assert replies[-1]["home_done"] is True, replies[-1]
        return replies

    # --- deterministic raw input ------------------------------------------------------

    def draw(self, n: int, tracker: str | None = None) -> list[bytes]:
        """``n`` raw-sample payloads drawn from the simulator at its commanded pose, not sent.

        Pause the simulator first when the order of arrival matters.
        """
        sim = self.sims[self._tracker(tracker)]
        return [sample_to_json(sim.sample()) for _ in range(n)]

    def publish_raw(self, payloads: Sequence[bytes], tracker: str | None = None) -> None:
        """Puts raw payloads as they are (congestion control BLOCK: none is dropped)."""
        tracker = self._tracker(tracker)
        publisher = self._raw.get(tracker)
        if publisher is None:
            publisher = self._raw[tracker] = self.session.declare_publisher(
                TrackerKeys(self.prefix, tracker).raw,
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        for payload in payloads:
            publisher.put(payload)

    def burst(self, payloads: Sequence[bytes], tracker: str | None = None) -> list[dict[str, Any]]:
        """Publishes sample payloads and returns their homed poses, in the same order.

        Matches by ``seq``, counting only poses that arrive after this call starts.
        """
        tracker = self._tracker(tracker)
        seqs = [loads(p)["seq"] for p in payloads]
        wanted = set(seqs)
        assert len(wanted) == len(seqs), "burst payloads need distinct seqs"
        collector = self.homed[tracker]
        start = collector.mark()
        self.publish_raw(payloads, tracker)
        docs = gather(
            collector,
            lambda d: d["seq"] in wanted,
            len(seqs),
            start=start,
            what="homed poses of the burst",
        )
        by_seq = {d["seq"]: d for d in docs}
        return [by_seq[s] for s in seqs]


@contextlib.contextmanager
def open_cell(
    service: ServiceProcess,
    connect: str,
    trackers: Sequence[str] = ("vive1",),
    **kwargs: Any,
) -> Iterator[Cell]:
    """A :class:`Cell` on a running service, the test's client session connected to ``connect``."""
    with open_session("client", connect=[connect]) as session:
        cell = Cell(service, session, connect, trackers, **kwargs)
        try:
            yield cell.start()
        finally:
            cell.close()


@contextlib.contextmanager
def served(
    folder: Path,
    args: Sequence[str] = (),
    trackers: Sequence[str] = ("vive1",),
    **kwargs: Any,
) -> Iterator[Cell]:
    """`tracker-homing serve` (peer, on a free port, files in ``folder``) and a :class:`Cell`.

    ``args`` are extra serve options; ``kwargs`` go to :class:`Cell`.
    """
    tracker_args = [a for t in trackers for a in ("--tracker", t)]
    with (
        ServiceProcess(folder, [*tracker_args, *args]) as service,
        open_cell(service, service.endpoint, trackers, **kwargs) as cell,
    ):
        yield cell


# ---------------------------------------------------------------------- ground-truth checks
def taught_frame_sigma_rad(noise_mm: float, n: int) -> float:
    """A generous bound on the per-axis small-angle error of the taught R_bc [rad].

    The frame comes from three window means, each off by N(0, (noise/sqrt(n))^2) per axis.
    X tilts by the error of P2 - P1 across X (sigma * sqrt(2/n)) over |P1P2|; the rotation
    about X is the error of P3 - P1 normal to the plane over the distance of P3 from the X
    axis. Taking the shorter lever for every axis and a factor 2 for the coupling between
    the two (X tilt moving P3's lever) bounds each component from above.
    """
    p1, p2, p3 = (np.array(p) for p in TEACH_POINTS)
    x = (p2 - p1) / np.linalg.norm(p2 - p1)
    lever = min(float(np.linalg.norm(p2 - p1)), float(np.linalg.norm(np.cross(x, p3 - p1))))
    return 2.0 * noise_mm * 1e-3 * math.sqrt(2.0 / n) / lever


@dataclass(frozen=True)
class PoseCheck:
    """Errors of K homed poses against the truth: mean error and scatter, per axis."""

    mean_position_m: FloatArray  # mean of p_meas - p_true, F_c axes [m]
    scatter_position_m: FloatArray  # sample std of p_meas per axis [m]
    mean_rotation_rad: FloatArray  # rotation vector of R_true^T mean(R_meas) [rad]
    scatter_rotation_rad: FloatArray  # sample std of the rotation vectors per axis [rad]

    @property
    def position_mm(self) -> float:
        """|mean position error| [mm]."""
        return float(np.linalg.norm(self.mean_position_m)) * 1e3

    @property
    def rotation_deg(self) -> float:
        """Angle of the mean rotation error [deg]."""
        return math.degrees(float(np.linalg.norm(self.mean_rotation_rad)))


def pose_check(
    docs: Sequence[dict[str, Any]], position: Sequence[float], rotation: Rotation
) -> PoseCheck:
    """Compares homed-pose documents to the expected pose (``rotation`` is R_c,tr expected)."""
    positions = np.array([[d["position"][k] for k in "xyz"] for d in docs])
    quats = np.array([[d["orientation"][k] for k in "xyzw"] for d in docs])  # scalar last
    measured = Rotation.from_quat(quats)
    errors = (rotation.inv() * measured).as_rotvec()
    return PoseCheck(
        mean_position_m=positions.mean(axis=0) - np.asarray(position, dtype=float),
        scatter_position_m=positions.std(axis=0, ddof=1),
        mean_rotation_rad=(rotation.inv() * measured.mean()).as_rotvec(),
        scatter_rotation_rad=errors.std(axis=0, ddof=1),
    )


def assert_pose(
    check: PoseCheck,
    sigma_position_m: float,
    sigma_rotation_rad: float,
    *,
    noise_mm: float,
    noise_deg: float,
) -> None:
    """Mean errors within 3 sigma; per-sample scatter within 30 % of the simulator's noise.

    ``sigma_*`` are per-axis standard deviations of the mean errors (each test derives
    them). The error vector must lie in the sphere through the corners of the +-3 sigma
    box, |e| <= 3 sqrt(3) sigma (chance of a false failure 6e-6 per check). A per-axis
    3 sigma test would trip by chance in ~1.6 % of poses (6 axes x 0.27 %), and since the
    seeded simulator gives a window the same samples run after run, such a draw fails
    every time (the first 50 noise rows of seed 1 average 3.3 sigma on one axis).
    The scatter of the samples must be the sensor noise itself: with a few hundred
    samples the sample std is within ~5 % of sigma, so 30 % is a 6-sigma margin.
    """
    limit_p = 3.0 * math.sqrt(3.0) * sigma_position_m
    limit_r = 3.0 * math.sqrt(3.0) * sigma_rotation_rad
    assert float(np.linalg.norm(check.mean_position_m)) <= limit_p, (
        f"mean position error {check.mean_position_m * 1e3} mm, limit {limit_p * 1e3:.4f} mm"
    )
    assert float(np.linalg.norm(check.mean_rotation_rad)) <= limit_r, (
        f"mean rotation error {np.degrees(check.mean_rotation_rad)} deg, "
        f"limit {math.degrees(limit_r):.5f} deg"
    )
    sp, sr = noise_mm * 1e-3, math.radians(noise_deg)
    assert np.all(np.abs(check.scatter_position_m / sp - 1.0) < 0.3), check.scatter_position_m
    assert np.all(np.abs(check.scatter_rotation_rad / sr - 1.0) < 0.3), check.scatter_rotation_rad


def scipy_rotation(q: Quat) -> Rotation:
    """A (w, x, y, z) quaternion as a scipy Rotation."""
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w])
