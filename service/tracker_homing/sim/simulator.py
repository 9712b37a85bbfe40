"""A simulated 6-DoF tracker with a hidden base frame, for tests and the demo.

The simulator holds a random (seeded) transform of the cell frame F_c into the
base-station frame F_b: ``R_bc`` and ``p_bc`` (the origin O_c = P1, in F_b [m]).
It is told where the tracker is as a pose in F_c and publishes what a real
tracker would report, raw samples in F_b (contract §5)::

    p_b = p_bc + R_bc p_c + n_p            n_p ~ N(0, noise_mm^2) per axis [mm → m]
    R_b,tr = R_bc R_c,tr Exp([n_r]x)       n_r ~ N(0, noise_deg^2) per axis [deg → rad]

The orientation noise is a rotation vector applied in the tracker frame; each
quaternion is sent as q or -q at random. A tracker that carries a tool (``tip_offset_m``,
t_tr in F_tr) is told where the tool's TIP is: it reports its own origin,
``p_b = p_tip_b − R_b,tr t_tr`` (plus the noise), and :meth:`SimulatedTracker.wobble` turns it
about a tip held still, as a person does for a pivot calibration. ``seq`` counts up from 0
and ``stamp`` is the wall time [s]. The ground truth never leaves the simulator except through
:attr:`SimulatedTracker.truth` and the ``sim/truth`` queryable, so a test can
check that the service recovers it.

Several trackers can share one hidden frame (:class:`SimulatedCell`, one ``sim`` process
for ``vive1`` and a reference tracker ``ref1``), and that frame can be moved as a bumped base
station moves it (:meth:`SharedBase.move`): every tracker's raw samples then change by the
same rigid motion of F_b, ``p_b' = R_d p_b + t_d``, ``R_b,tr' = R_d R_b,tr``.

Samples go to *sinks* (:class:`SampleSink`); the default one publishes JSON on
``{prefix}/{id}/raw``. Other transports plug in as extra sinks, see
:func:`build_extra_sinks`: :class:`MavlinkSink` sends each sample as a MAVLink
``VISION_POSITION_ESTIMATE`` (``--mavlink-out udpout:HOST:PORT``), in the
REXYGEN convention (mm, R_b,tr row by row in ``covariance[0..8]``) or the
standard one (metres, roll/pitch/yaw rad), MAVLink 2 or 1. With
``--mavlink-out`` the Zenoh raw publishing is off unless ``--zenoh-raw`` is
given; the Zenoh session still serves ``sim/goto`` and ``sim/truth``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import orjson
import zenoh

from ..contract.keys import DEFAULT_PREFIX, TrackerKeys
from ..contract.payloads import quaternion_json, vector_json
from ..core.rotations import (
    IDENTITY_QUAT,
    FloatArray,
    Mat3,
    Quat,
    Vec3,
    matrix_to_quat,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    zyx_deg_to_matrix,
)
from ..io.mavlink_udp import open_udpout
from ..wire.mavlink_codec import (
    DEFAULT_COMPID,
    DEFAULT_SYSID,
    Convention,
    check_convention,
    encode_raw_pose,
)

__all__ = [
    "BaseOffset",
    "MavlinkSink",
    "SampleSink",
    "SharedBase",
    "SimSample",
    "SimTruth",
    "SimulatedCell",
    "SimulatedTracker",
    "ZenohSink",
    "parse_base_json",
    "parse_pivot_json",
    "parse_pose_json",
]

"""The simulator's queryables under ``{prefix}/{id}/sim/``."""
MAX_BASE_SHIFT_MM = 100_000.0
"""``sim base`` moves F_b by at most this much [mm] (100 m)."""


log = logging.getLogger("tracker_homing.sim")

_NOISE_BLOCK = 256  # noise rows drawn from the generator at once
_MAX_LAG_S = 0.25  # behind schedule by more than this: skip ahead instead of bursting

Rotation = Quat | Mat3 | FloatArray


@dataclass(frozen=True, slots=True)
class SimSample:
    """One simulated raw sample: the tracker pose in F_b.

    ``position`` [m]; ``orientation`` unit quaternion (w, x, y, z) of R_b,tr with
    the random sign it is sent with; ``stamp`` wall time [s]; ``seq`` from 0.
    """

    seq: int
    stamp: float
    position: Vec3
    orientation: Quat


@dataclass(frozen=True, slots=True)
class SimTruth:
    """The hidden transform of F_c into F_b: ``p_b = p_bc + R_bc p_c``."""

    r_bc: Mat3
    p_bc: Vec3

    @property
    def q_bc(self) -> Quat:
        """R_bc as a unit quaternion (w >= 0)."""
        return matrix_to_quat(self.r_bc)

    def to_base(self, position_c: Vec3, rotation_c: Rotation = IDENTITY_QUAT) -> tuple[Vec3, Quat]:
        """Noise-free pose in F_b (p_b [m], q_b,tr) of a pose given in F_c."""
        r = self.r_bc
        x, y, z = (float(v) for v in position_c)
        p_b = (
            self.p_bc[0] + r[0][0] * x + r[0][1] * y + r[0][2] * z,
            self.p_bc[1] + r[1][0] * x + r[1][1] * y + r[1][2] * z,
            self.p_bc[2] + r[2][0] * x + r[2][1] * y + r[2][2] * z,
        )
        q_b = quat_normalize(quat_multiply(self.q_bc, as_quat(rotation_c)))
        return p_b, q_b

    def moved(self, translate_m: Vec3, r_delta: Mat3) -> SimTruth:
        """This frame after F_b moved: rotated by ``r_delta`` about its origin, then shifted by
        ``translate_m`` [m]: ``R_bc' = R_d R_bc``, ``p_bc' = R_d p_bc + t_d``."""
        r, p = r_delta, self.p_bc
        r_bc = tuple(
            tuple(sum(r[i][k] * self.r_bc[k][j] for k in range(3)) for j in range(3))
            for i in range(3)
        )
        p_bc = tuple(sum(r[i][k] * p[k] for k in range(3)) + translate_m[i] for i in range(3))
        return SimTruth(r_bc=r_bc, p_bc=p_bc)  # type: ignore[arg-type]

    def to_json(self) -> dict[str, Any]:
        """The ``sim/truth`` reply: ``{"r_bc": [[...]], "p_bc": {x,y,z}, "q_bc": {x,y,z,w}}``."""
        return {
            "r_bc": [list(row) for row in self.r_bc],
            "p_bc": vector_json(self.p_bc),
            "q_bc": quaternion_json(self.q_bc),
        }


@dataclass(frozen=True, slots=True)
class BaseOffset:
    """Where F_b is relative to where the simulation began: rotated by ``rotate_deg``
    (roll, pitch, yaw [deg]; R_d = Rz(yaw) Ry(pitch) Rx(roll)) about its origin, then
    shifted by ``translate_mm`` [mm]."""

    translate_mm: Vec3 = (0.0, 0.0, 0.0)
    rotate_deg: Vec3 = (0.0, 0.0, 0.0)

    @property
    def r_delta(self) -> Mat3:
        """R_d, the rotation of F_b."""
        roll, pitch, yaw = self.rotate_deg
        return zyx_deg_to_matrix(yaw, pitch, roll)

    @property
    def t_delta_m(self) -> Vec3:
        """t_d, the shift of F_b [m]."""
        x, y, z = self.translate_mm
        return (x * 1e-3, y * 1e-3, z * 1e-3)

    def to_json(self) -> dict[str, Any]:
        """``{"translate_mm": {x,y,z}, "rotate_deg": {roll,pitch,yaw}}``."""
        x, y, z = self.translate_mm
        roll, pitch, yaw = self.rotate_deg
        return {
            "translate_mm": {"x": x, "y": y, "z": z},
            "rotate_deg": {"roll": roll, "pitch": pitch, "yaw": yaw},
        }


class SharedBase:
    """The hidden frame shared by the trackers of one simulated cell; thread-safe.

    :meth:`move` sets where F_b is relative to where it began (not cumulative: a zero
    offset puts it back) and applies it to every attached tracker at once.
    """

    def __init__(self, initial: SimTruth) -> None:
        self.initial = initial
        self._lock = threading.Lock()
        self._truth = initial
        self._offset = BaseOffset()
        self._trackers: list[SimulatedTracker] = []

    @property
    def truth(self) -> SimTruth:
        """The transform of F_c into the (possibly moved) F_b now in force."""
        return self._truth

    @property
    def offset(self) -> BaseOffset:
        """The displacement of F_b from where it began."""
        return self._offset

    def attach(self, tracker: SimulatedTracker) -> SimTruth:
        """Register ``tracker`` (called by its constructor); returns the truth in force."""
        with self._lock:
            self._trackers.append(tracker)
            return self._truth

    def move(self, offset: BaseOffset) -> dict[str, int]:
        """Put F_b at ``offset`` from where it began, for every tracker.

        Returns, per tracker id, the first ``seq`` whose sample reflects the move.
        """
        with self._lock:
            truth = self.initial.moved(offset.t_delta_m, offset.r_delta)
            self._truth, self._offset = truth, offset
            return {tracker.tracker_id: tracker.rebase(truth) for tracker in self._trackers}


def as_quat(rotation: Rotation) -> Quat:
    """A unit quaternion (w, x, y, z) from a quaternion or a 3x3 rotation matrix."""
    arr = np.asarray(rotation, dtype=np.float64)
    if arr.shape == (4,):
        n = float(np.linalg.norm(arr))
        if not math.isfinite(n) or n < 1e-9:
            raise ValueError("quaternion must be finite and non-zero")
        w, x, y, z = (float(v) / n for v in arr)
        return (w, x, y, z)
    if arr.shape == (3, 3):
        if not np.all(np.isfinite(arr)):
            raise ValueError("rotation matrix must be finite")
        return matrix_to_quat(arr)
    raise ValueError(f"rotation must be a quaternion (4,) or a matrix (3, 3), not {arr.shape}")


def random_truth(rng: np.random.Generator) -> SimTruth:
    """A uniformly random R_bc and an origin p_bc in a ±2 m box [m]."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    r_bc = quat_to_matrix((float(q[0]), float(q[1]), float(q[2]), float(q[3])))
    p = rng.uniform(-2.0, 2.0, 3)
    return SimTruth(r_bc=r_bc, p_bc=(float(p[0]), float(p[1]), float(p[2])))


class SampleSink(Protocol):
    """Where simulated samples go. ``emit`` is called from the publishing thread."""

    def emit(self, sample: SimSample) -> None:
        """Send one sample; must be cheap and must not raise for transient errors."""

    def close(self) -> None:
        """Release the transport (called once by :meth:`SimulatedTracker.stop`)."""


def sample_to_json(sample: SimSample, rotmat: bool = False) -> bytes:
    """The raw-sample JSON (contract §5) of a sample (``rotmat`` instead of ``orientation``)."""
    doc: dict[str, Any] = {"position": vector_json(sample.position)}
    if rotmat:
        doc["rotmat"] = quat_to_matrix(sample.orientation)
    else:
        doc["orientation"] = quaternion_json(sample.orientation)
    doc["stamp"] = sample.stamp
    doc["seq"] = sample.seq
    return orjson.dumps(doc)


class ZenohSink:
    """Publishes samples as JSON (``application/json``) on a key, by default ``{prefix}/{id}/raw``.

    Congestion control defaults to BLOCK so that bursts (:meth:`SimulatedTracker.send_samples`)
    are not dropped silently; pass DROP to behave like a lossy sensor.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        rotmat: bool = False,
        congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK,
    ) -> None:
        self.key = key
        self._rotmat = rotmat
        self._publisher = session.declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=congestion_control,
        )

    def emit(self, sample: SimSample) -> None:
        """Publish one sample."""
        self._publisher.put(sample_to_json(sample, self._rotmat))

    def close(self) -> None:
        """Undeclare the publisher (a no-op once the session is closed)."""
        with contextlib.suppress(zenoh.ZError):
            self._publisher.undeclare()


class MavlinkSink:
    """Sends samples to ``udpout:HOST:PORT`` as ``VISION_POSITION_ESTIMATE``, one datagram each.

    ``convention`` ``rexygen`` (x, y, z = p_b [mm], covariance[0..8] = R_b,tr row
    by row) or ``standard`` (p_b [m], roll/pitch/yaw [rad]); ``mavlink_version``
    1 or 2 (a REXYGEN MAVLink 1 frame carries the extension fields, as pymavlink's
    ``force_mavlink1`` packs them). ``usec`` = round(stamp * 1e6); the MAVLink
    sequence number is ``seq`` mod 256. Send errors are counted in ``errors``.
    """

    def __init__(
        self,
        endpoint: str,
        convention: Convention = "rexygen",
        mavlink_version: int = 2,
        *,
        sysid: int = DEFAULT_SYSID,
        compid: int = DEFAULT_COMPID,
    ) -> None:
        if mavlink_version not in (1, 2):
            raise ValueError(f"MAVLink version must be 1 or 2, got {mavlink_version!r}")
        if not (0 <= sysid <= 255 and 0 <= compid <= 255):
            raise ValueError("MAVLink system and component ids are 0..255")
        self.endpoint = endpoint
        self.convention = check_convention(convention)
        self.mavlink_version = mavlink_version
        self.sysid = sysid
        self.compid = compid
        self._sock, self._addr = open_udpout(endpoint)
        self.sent = 0
        self.errors = 0

    def encode(self, sample: SimSample) -> bytes:
        """The MAVLink frame of one sample."""
        return encode_raw_pose(
            sample.position,
            sample.orientation,
            max(0, round(sample.stamp * 1e6)),
            self.convention,
            mavlink_version=self.mavlink_version,
            sysid=self.sysid,
            compid=self.compid,
            seq=sample.seq,
        )

    def emit(self, sample: SimSample) -> None:
        """Send one sample (an OSError is counted, not raised)."""
        try:
            self._sock.sendto(self.encode(sample), self._addr)
        except OSError as exc:
            self.errors += 1
            log.debug("sim: MAVLink send failed: %s", exc)
            return
        self.sent += 1

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()


class SimulatedTracker:
    """A tracker that publishes noisy raw samples in F_b of a pose commanded in F_c.

    ``rate_hz`` samples per second; ``noise_mm`` position sigma per axis [mm];
    ``noise_deg`` orientation sigma per axis of the rotation-vector noise [deg];
    ``seed`` fixes the hidden frame and the noise. ``truth`` replaces the random
    hidden frame; ``base`` shares one with other trackers (see :class:`SimulatedCell`).
    ``session=None`` publishes only to ``extra_sinks``.

    Thread-safe: :meth:`move_to`, :meth:`jump`, :meth:`pause`, :meth:`resume` and
    :meth:`send_samples` may be called from any thread while it runs.
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        tracker_id: str,
        prefix: str = DEFAULT_PREFIX,
        rate_hz: float = 250.0,
        noise_mm: float = 0.3,
        noise_deg: float = 0.05,
        seed: int = 0,
        *,
        truth: SimTruth | None = None,
        base: SharedBase | None = None,
        rotmat: bool = False,
        random_signs: bool = True,
        congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK,
        extra_sinks: Sequence[SampleSink] = (),
        tip_offset_m: Vec3 | None = None,
    ) -> None:
        if not rate_hz > 0.0 or not math.isfinite(rate_hz):
            raise ValueError("rate_hz must be positive")
        if noise_mm < 0.0 or noise_deg < 0.0:
            raise ValueError("noise must be >= 0")
        self.tracker_id = tracker_id
        self.prefix = prefix
        self.key = TrackerKeys(prefix, tracker_id).raw
        self.rate_hz = float(rate_hz)
        self.noise_mm = float(noise_mm)
        self.noise_deg = float(noise_deg)
        self._sigma_p = self.noise_mm * 1e-3
        self._sigma_r = math.radians(self.noise_deg)
        self._random_signs = random_signs
        if truth is not None and base is not None:
            raise ValueError("give a truth or a shared base, not both")
        self._rng = np.random.default_rng(seed)
        if base is None:
            base = SharedBase(truth if truth is not None else random_truth(self._rng))
        self.base = base
        self._truth = base.attach(self)
        self._session = session
        self._rotmat = rotmat
        self._congestion_control = congestion_control
        self._extra_sinks = list(extra_sinks)
        self._sinks: list[SampleSink] = []
        self.tip_offset_m: Vec3 | None = None if tip_offset_m is None else _as_vec3(tip_offset_m)
        """t_tr of the tool the tracker carries [m], or None: the commanded pose is the tip's."""
        self._wobble: _WobbleScript | None = None

        # Commanded pose in F_c and its noise-free image in F_b (swapped as one tuple).
        self._commanded: tuple[Vec3, Quat] = ((0.0, 0.0, 0.0), IDENTITY_QUAT)
        self._target_b: tuple[Vec3, Quat] = self._origin_b(self._truth, *self._commanded)
        self._pending_jump: tuple[int, Vec3] | None = None  # (at samples_sent, offset in F_c)

        self._emit_lock = threading.Lock()  # one sample at a time: seq, noise, sinks
        self._cv = threading.Condition()
        self._paused = False
        self._parked = False  # the thread is waiting in the paused state
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._seq = 0
        self._noise: list[list[float]] = []
        self._signs: list[bool] = []
        self._noise_i = 0

    # ------------------------------------------------------------------ properties
    @property
    def truth(self) -> SimTruth:
        """The hidden R_bc and p_bc [m] now in force (the shared base may have moved)."""
        return self._truth

    @property
    def commanded(self) -> tuple[Vec3, Quat]:
        """The pose now commanded, in F_c: (p_c [m], q_c,tr)."""
        return self._commanded

    @property
    def samples_sent(self) -> int:
        """Samples emitted so far (also the next ``seq``)."""
        return self._seq

    @property
    def paused(self) -> bool:
        """True while the periodic publishing is paused (a lost tracker)."""
        return self._paused

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop`."""
        return self._thread is not None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> SimulatedTracker:
        """Declare the sinks and start the publishing thread."""
        if self._thread is not None:
            raise RuntimeError("simulator already started")
        self._open_sinks()
        with self._cv:
            self._stopping = False
        self._thread = threading.Thread(
            target=self._run, name=f"sim-{self.tracker_id}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (joined within 1 s) and close the sinks. Idempotent."""
        with self._cv:
            self._stopping = True
            self._cv.notify_all()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=1.0)
        with self._emit_lock:
            sinks, self._sinks = self._sinks, []
        for sink in sinks:
            try:
                sink.close()
            except Exception:  # a sink failing to close must not stop the others
                log.exception("sim: closing a sink failed")

    def __enter__(self) -> SimulatedTracker:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _open_sinks(self) -> None:
        sinks: list[SampleSink] = []
        if self._session is not None:
            sinks.append(
                ZenohSink(
                    self._session,
                    self.key,
                    rotmat=self._rotmat,
                    congestion_control=self._congestion_control,
                )
            )
        sinks.extend(self._extra_sinks)
        with self._emit_lock:
            self._sinks = sinks

    # ------------------------------------------------------------------ control
    def move_to(self, position_c: Sequence[float], rotation_c: Rotation = IDENTITY_QUAT) -> None:
        """Put the tracker at ``position_c`` [m] with orientation ``rotation_c`` (R_c,tr), in F_c.

        ``rotation_c`` is a quaternion (w, x, y, z) or a 3x3 matrix. Takes effect
        from the next sample; cancels a pending :meth:`jump`.
        """
        p = _as_vec3(position_c)
        q = as_quat(rotation_c)
        with self._emit_lock:
            self._pending_jump = None
            self._wobble = None
            self._set_commanded(p, q)

    def wobble(self, tilt_deg: float = 30.0, period_s: float = 2.0) -> None:
        """Turn about the commanded position (the tip, with a tool) as in a pivot calibration:
        the orientation tilts by ``tilt_deg`` from the commanded one, the direction of the tilt
        going round once every ``period_s`` [s] of samples, until :meth:`move_to`."""
        if not (0.0 < tilt_deg <= 90.0 and 0.0 < period_s <= 3600.0):
            raise ValueError("the wobble needs 0 < tilt_deg <= 90 and 0 < period_s <= 3600")
        with self._emit_lock:
            p, q = self._commanded
            self._wobble = _WobbleScript(
                p, q, math.radians(tilt_deg), period_s * self.rate_hz, self._seq
            )

    def jump(self, offset_c: Sequence[float] = (0.01, 0.0, 0.0), after_samples: int = 0) -> None:
        """Move the commanded position by ``offset_c`` [m, F_c] after ``after_samples`` samples.

        The default is a sudden 10 mm step along X_c: emitted in the middle of a
        teach window it must make the service reject the window (``moved``).
        """
        if after_samples < 0:
            raise ValueError("after_samples must be >= 0")
        offset = _as_vec3(offset_c)
        with self._emit_lock:
            if after_samples == 0:
                self._apply_offset(offset)
            else:
                self._pending_jump = (self._seq + after_samples, offset)

    def pause(self) -> None:
        """Stop the periodic publishing (the tracker is lost); :meth:`send_samples` still works.

        Returns once the publishing thread is parked (within one period), so no
        periodic sample is emitted after it returns.
        """
        with self._cv:
            self._paused = True
            self._cv.notify_all()
            thread = self._thread
            if thread is not None and thread.is_alive():
                self._cv.wait_for(
                    lambda: self._parked or self._stopping or not thread.is_alive(), timeout=1.0
                )

    def resume(self) -> None:
        """Restart the periodic publishing, on a fresh schedule."""
        with self._cv:
            self._paused = False
            self._cv.notify_all()

    def send_samples(self, n: int) -> list[SimSample]:
        """Emit ``n`` samples now from the caller's thread (deterministic bursts, e.g. paused)."""
        if not self._sinks and self._session is not None:
            raise RuntimeError("start() the simulator before sending samples")
        return [self._emit() for _ in range(n)]

    def sample(self) -> SimSample:
        """Draw the next sample without sending it (advances ``seq`` and the noise)."""
        with self._emit_lock:
            return self._next_sample()

    def rebase(self, truth: SimTruth) -> int:
        """Use ``truth`` from the next sample on (called by :meth:`SharedBase.move`).

        Returns that sample's ``seq``.
        """
        with self._emit_lock:
            self._truth = truth
            self._target_b = self._origin_b(truth, *self._commanded)
            return self._seq

    # ------------------------------------------------------------------ internals
    def _set_commanded(self, p: Vec3, q: Quat) -> None:
        self._commanded = (p, q)
        self._target_b = self._origin_b(self._truth, p, q)

    def _origin_b(self, truth: SimTruth, p_c: Vec3, q_c: Quat) -> tuple[Vec3, Quat]:
        """The noise-free pose in F_b of the tracker origin when the tip is at ``p_c``."""
        p_b, q_b = truth.to_base(p_c, q_c)
        t = self.tip_offset_m
        if t is None:
            return p_b, q_b
        (r0, r1, r2) = quat_to_matrix(q_b)
        x = p_b[0] - (r0[0] * t[0] + r0[1] * t[1] + r0[2] * t[2])
        y = p_b[1] - (r1[0] * t[0] + r1[1] * t[1] + r1[2] * t[2])
        z = p_b[2] - (r2[0] * t[0] + r2[1] * t[1] + r2[2] * t[2])
        return (x, y, z), q_b

    def _apply_offset(self, offset: Vec3) -> None:
        (x, y, z), q = self._commanded
        self._set_commanded((x + offset[0], y + offset[1], z + offset[2]), q)

    def _refill_noise(self) -> None:
        self._noise = self._rng.standard_normal((_NOISE_BLOCK, 6)).tolist()
        self._signs = (self._rng.random(_NOISE_BLOCK) < 0.5).tolist()
        self._noise_i = 0

    def _next_sample(self) -> SimSample:
        """Caller holds ``_emit_lock``."""
        if self._wobble is not None:
            p, q = self._wobble.at(self._seq)
            self._commanded = (p, q)
            self._target_b = self._origin_b(self._truth, p, q)
        if self._pending_jump is not None and self._seq >= self._pending_jump[0]:
            offset = self._pending_jump[1]
            self._pending_jump = None
            self._apply_offset(offset)
        if self._noise_i >= len(self._noise):
            self._refill_noise()
        n = self._noise[self._noise_i]
        flip = self._random_signs and self._signs[self._noise_i]
        self._noise_i += 1

        (px, py, pz), q_b = self._target_b
        sp, sr = self._sigma_p, self._sigma_r
        position = (px + sp * n[0], py + sp * n[1], pz + sp * n[2])
        vx, vy, vz = sr * n[3], sr * n[4], sr * n[5]
        angle = math.sqrt(vx * vx + vy * vy + vz * vz)
        if angle > 0.0:
            s = math.sin(0.5 * angle) / angle
            q_noise = (math.cos(0.5 * angle), vx * s, vy * s, vz * s)
            q = quat_multiply(q_b, q_noise)
        else:
            q = q_b
        if flip:
            q = (-q[0], -q[1], -q[2], -q[3])
        sample = SimSample(seq=self._seq, stamp=time.time(), position=position, orientation=q)
        self._seq += 1
        return sample

    def _emit(self) -> SimSample:
        with self._emit_lock:
            sample = self._next_sample()
            for sink in self._sinks:
                try:
                    sink.emit(sample)
                except Exception:  # keep publishing: a transient transport error is not fatal
                    log.exception("sim: sink failed on seq %d", sample.seq)
        return sample

    def _run(self) -> None:
        """Deadline-based loop: next_t += period, sleep until then; skip ahead when far behind."""
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while True:
            with self._cv:
                if self._paused and not self._stopping:
                    self._parked = True
                    self._cv.notify_all()
                    self._cv.wait_for(lambda: not self._paused or self._stopping)
                    self._parked = False
                    next_t = time.monotonic()
                if self._stopping:
                    return
            self._emit()
            next_t += period
            with self._cv:
                delay = next_t - time.monotonic()
                if delay > 0.0:
                    if self._cv.wait_for(lambda: self._stopping, timeout=delay):
                        return
                elif delay < -_MAX_LAG_S:
                    next_t = time.monotonic()


@dataclass(frozen=True, slots=True)
class _WobbleScript:
    """A turn about a fixed point: R_c,tr(k) = R · Exp(tilt · (cos φ_k, sin φ_k, 0)), with
    φ_k = 2π (k − k_0) / period_samples, the position held (the tip, with a tool)."""

    position: Vec3
    orientation: Quat
    tilt_rad: float
    period_samples: float
    first_seq: int = 0

    def at(self, seq: int) -> tuple[Vec3, Quat]:
        """The pose in F_c commanded for sample ``seq``."""
        phase = 2.0 * math.pi * (seq - self.first_seq) / self.period_samples
        half = 0.5 * self.tilt_rad
        tilt = (
            math.cos(half),
            math.sin(half) * math.cos(phase),
            math.sin(half) * math.sin(phase),
            0.0,
        )
        return self.position, quat_normalize(quat_multiply(self.orientation, tilt))


class SimulatedCell:
    """Several simulated trackers sharing one hidden base frame, as in one ``sim`` process.

    The base frame comes from ``seed`` (or ``truth``) exactly as a lone
    :class:`SimulatedTracker`'s would; tracker ``i`` draws its noise from ``seed + i``.
    ``extra_sinks`` maps tracker ids to their extra sinks; ``tip_offset_m`` is the tool every
    tracker carries (None: none). Thread-safe like the trackers.
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        tracker_ids: Sequence[str],
        prefix: str = DEFAULT_PREFIX,
        rate_hz: float = 250.0,
        noise_mm: float = 0.3,
        noise_deg: float = 0.05,
        seed: int = 0,
        *,
        truth: SimTruth | None = None,
        rotmat: bool = False,
        congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK,
        extra_sinks: Mapping[str, Sequence[SampleSink]] | None = None,
        tip_offset_m: Vec3 | None = None,
    ) -> None:
        if not tracker_ids or len(set(tracker_ids)) != len(tracker_ids):
            raise ValueError("a simulated cell needs distinct tracker ids")
        initial = truth if truth is not None else random_truth(np.random.default_rng(seed))
        self.base = SharedBase(initial)
        self.trackers = {
            tracker_id: SimulatedTracker(
                session,
                tracker_id,
                prefix=prefix,
                rate_hz=rate_hz,
                noise_mm=noise_mm,
                noise_deg=noise_deg,
                seed=seed + i,
                base=self.base,
                rotmat=rotmat,
                congestion_control=congestion_control,
                extra_sinks=(extra_sinks or {}).get(tracker_id, ()),
                tip_offset_m=tip_offset_m,
            )
            for i, tracker_id in enumerate(tracker_ids)
        }

    def move_base(self, offset: BaseOffset) -> dict[str, int]:
        """Put F_b at ``offset`` from where it began; the first ``seq`` per tracker."""
        return self.base.move(offset)

    def start(self) -> SimulatedCell:
        """Start every tracker's publishing."""
        for tracker in self.trackers.values():
            tracker.start()
        return self

    def stop(self) -> None:
        """Stop every tracker (idempotent)."""
        for tracker in self.trackers.values():
            tracker.stop()

    def __enter__(self) -> SimulatedCell:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _as_vec3(v: Sequence[float] | FloatArray) -> Vec3:
    x, y, z = (float(c) for c in v)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError("position must be finite")
    return (x, y, z)


def _json_object(payload: bytes, shape: str) -> dict[str, Any]:
    try:
        doc = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"payload is not JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise ValueError(f"expected {shape}")
    return doc


def _rpy(doc: Any) -> Vec3:
    if not isinstance(doc, dict):
        raise TypeError('expected {"roll": .., "pitch": .., "yaw": ..} in degrees')
    return _as_vec3((doc["roll"], doc["pitch"], doc["yaw"]))


def parse_pose_json(payload: bytes) -> tuple[Vec3, Quat]:
    """Parse a ``sim/goto`` payload: ``{"position": {x,y,z}, "orientation": {x,y,z,w}}`` in F_c.

    ``orientation`` may be left out (identity) or replaced by ``"rotmat": [[...]]`` or by
    ``"rpy_deg": {"roll", "pitch", "yaw"}`` (R_c,tr = Rz(yaw) Ry(pitch) Rx(roll)).
    Raises ValueError with a message for a person.
    """
    shape = '{"position": {"x": .., "y": .., "z": ..}, "orientation": ..}'
    doc = _json_object(payload, shape)
    if not isinstance(doc.get("position"), dict):
        raise ValueError(f"expected {shape}")
    try:
        pos = doc["position"]
        position = _as_vec3((pos["x"], pos["y"], pos["z"]))
        if doc.get("orientation") is not None:
            o = doc["orientation"]
            rotation: Rotation = (float(o["w"]), float(o["x"]), float(o["y"]), float(o["z"]))
        elif doc.get("rotmat") is not None:
            rotation = np.asarray(doc["rotmat"], dtype=np.float64)
        elif doc.get("rpy_deg") is not None:
            roll, pitch, yaw = _rpy(doc["rpy_deg"])
            rotation = np.asarray(zyx_deg_to_matrix(yaw, pitch, roll), dtype=np.float64)
        else:
            rotation = IDENTITY_QUAT
        return position, as_quat(rotation)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"bad pose: {exc!r}") from exc


def parse_base_json(payload: bytes) -> BaseOffset:
    """Parse a ``sim/base`` payload: ``{"translate_mm": {x,y,z}, "rotate_deg": {roll,pitch,yaw}}``.

    Either may be left out (zero). At most :data:`MAX_BASE_SHIFT_MM` per axis; ValueError
    with a message for a person.
    """
    doc = _json_object(payload, '{"translate_mm": {"x": ..}, "rotate_deg": {"roll": ..}}')
    unknown = sorted(set(doc) - {"translate_mm", "rotate_deg"})
    if unknown:
        raise ValueError(f"unknown field(s) {', '.join(unknown)}: use translate_mm, rotate_deg")
    try:
        shift = doc.get("translate_mm") or {"x": 0.0, "y": 0.0, "z": 0.0}
        translate = _as_vec3((shift["x"], shift["y"], shift["z"]))
        rotate = _rpy(doc.get("rotate_deg") or {"roll": 0.0, "pitch": 0.0, "yaw": 0.0})
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"bad base offset: {exc!r}") from exc
    if max(abs(v) for v in translate) > MAX_BASE_SHIFT_MM:
        raise ValueError(f"translate_mm must be within ±{MAX_BASE_SHIFT_MM:g} mm per axis")
    return BaseOffset(translate_mm=translate, rotate_deg=rotate)


def parse_pivot_json(payload: bytes) -> dict[str, float]:
    """A ``sim/pivot`` request ``{"tilt_deg": D, "period_s": S}`` (both optional: 30°, 2 s);
    ValueError for anything else."""
    doc = _json_object(payload, '{"tilt_deg": D, "period_s": S}') if payload.strip() else {}
    if not set(doc) <= {"tilt_deg", "period_s"}:
        raise ValueError('sim/pivot takes {"tilt_deg": D, "period_s": S}')
    out = {"tilt_deg": doc.get("tilt_deg", 30.0), "period_s": doc.get("period_s", 2.0)}
    for name, value in out.items():
        if type(value) not in (int, float) or not math.isfinite(value):
            raise ValueError(f"sim/pivot: {name} must be a number")
    tilt, period = float(out["tilt_deg"]), float(out["period_s"])
    if not (0.0 < tilt <= 90.0 and 0.0 < period <= 3600.0):
        raise ValueError("sim/pivot needs 0 < tilt_deg <= 90 and 0 < period_s <= 3600")
    return {"tilt_deg": tilt, "period_s": period}
