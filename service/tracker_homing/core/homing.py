"""The TrackerHoming state machine (SPEC 4): sans-I/O, one instance per tracker.

It takes accepted raw samples and commands and returns the block's outputs and
each command's result. Time is injected (``now``, seconds on any monotonic
clock); nothing here reads a clock, a file or a socket.

A completed homing (P3) or zeroing is returned as a :class:`Proposal`: the
caller persists ``proposal.state`` and then calls :meth:`TrackerHoming.accept`,
or :meth:`TrackerHoming.refuse` when saving failed, so that the state in memory
never gets ahead of the file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..contract.calibration import (
    CalibrationState,
    FrameQualityModel,
    Homing,
    Window,
    ZeroOffset,
)
from ..contract.params import HomingParams
from ..contract.payloads import Quaternion, Vector3
from .geometry import FrameRejected, PoseTransform, check_distance, frame_from_points, frame_quality
from .rotations import (
    FloatArray,
    Mat3,
    Quat,
    Vec3,
    chordal_mean,
    matrix_to_quat,
    matrix_to_zyx_deg,
    quat_normalize,
    quat_to_matrix,
    quats_to_matrices,
    rms_angle_deg,
    rms_distance,
    rotation_error,
)
from .samples import MAX_ABS_POSITION_M, Sample

AveragingCommand = Literal["teach", "zero"]
MAX_WINDOW = 100_000
_FRAME_TOLERANCE = 1e-6


@dataclass(frozen=True)
class CommandResult:
    """The outcome of a command: ok with details, or an error ``code`` and a sentence."""

    command: str
    ok: bool
    message: str
    code: str | None = None
    details: dict[str, Any] = field(default_factory=dict)

    def payload(self) -> dict[str, Any]:
        """The reply JSON of SPEC 5."""
        head: dict[str, Any] = {"ok": self.ok, "command": self.command}
        if not self.ok:
            head["error"] = self.code
        head["message"] = self.message
        return {**head, **self.details}


def error(command: str, code: str, message: str) -> CommandResult:
    """An error result."""
    return CommandResult(command=command, ok=False, message=message, code=code)


@dataclass(frozen=True)
class Proposal:
    """A completed homing or zeroing that takes effect once saved."""

    state: CalibrationState
    result: CommandResult


@dataclass(frozen=True)
class Pending:
    """The averaging in progress: which command, which point, how far."""

    command: AveragingCommand
    point: int | None
    collected: int
    target: int


class HomedPose:
    """The block's outputs for one accepted sample (positions [m], angles [deg])."""

    __slots__ = (
        "frame",
        "home_done",
        "orientation",
        "position",
        "rotmat",
        "seq",
        "stamp",
        "teach_point_order",
        "waiting_for_avg",
        "zero_done",
        "zyx_deg",
    )

    def __init__(
        self,
        seq: int,
        stamp: float,
        frame: str,
        position: Vec3,
        orientation: Quat,
        rotmat: Mat3,
        zyx_deg: Vec3,
        home_done: bool,
        zero_done: bool,
        teach_point_order: int,
        waiting_for_avg: bool,
    ) -> None:
        self.seq = seq
        self.stamp = stamp
        self.frame = frame
        self.position = position
        self.orientation = orientation
        self.rotmat = rotmat
        self.zyx_deg = zyx_deg
        self.home_done = home_done
        self.zero_done = zero_done
        self.teach_point_order = teach_point_order
        self.waiting_for_avg = waiting_for_avg


class _Averaging:
    """Samples collected for one teach or zero, in F_b."""

    __slots__ = ("command", "deadline", "point", "positions", "quats", "target")

    def __init__(self, command: AveragingCommand, point: int | None, target: int, deadline: float):
        self.command: AveragingCommand = command
        self.point = point
        self.target = target
        self.deadline = deadline
        self.positions: list[Vec3] = []
        self.quats: list[Quat] = []


@dataclass(frozen=True)
class _Mean:
    position: FloatArray
    rotation: FloatArray
    window: Window


def _vector(p: FloatArray) -> Vector3:
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _quaternion(r: FloatArray) -> Quaternion:
    w, x, y, z = matrix_to_quat(r)
    return Quaternion(x=x, y=y, z=z, w=w)


def vector_array(v: Vector3) -> FloatArray:
    """A :class:`Vector3` as a numpy array [m]."""
    return np.array([v.x, v.y, v.z])


def quaternion_matrix(q: Quaternion) -> FloatArray:
    """The rotation matrix of a stored (possibly slightly unnormalised) quaternion."""
    return np.array(quat_to_matrix(quat_normalize((q.w, q.x, q.y, q.z))))


def _transform_for(state: CalibrationState) -> PoseTransform:
    homing, zero = state.homing, state.zero
    r_bc = None if homing is None else np.array(homing.r_bc)
    p1 = None if homing is None else vector_array(homing.p1.position)
    p0 = None if zero is None else vector_array(zero.position)
    r0 = None if zero is None else quaternion_matrix(zero.orientation)
    return PoseTransform(r_bc=r_bc, p1=p1, p0=p0, r0=r0)


def check_state(state: CalibrationState) -> str | None:
    """Why a stored state is inconsistent (a sentence), or None when it is sound."""
    homing, zero = state.homing, state.zero
    positions = [w.position for w in (homing.p1, homing.p2, homing.p3)] if homing else []
    positions += [zero.position] if zero else []
    for p in positions:
        if not all(math.isfinite(v) and abs(v) <= MAX_ABS_POSITION_M for v in (p.x, p.y, p.z)):
            return f"a position is not finite or beyond ±{MAX_ABS_POSITION_M:g} m"
    if homing is not None:
        r_bc = np.array(homing.r_bc, dtype=float)
        if r_bc.shape != (3, 3) or not np.all(np.isfinite(r_bc)):
            return "r_bc is not a finite 3x3 matrix"
        if rotation_error(r_bc) > _FRAME_TOLERANCE:
            return "r_bc is not a rotation"
        points = [vector_array(w.position) for w in (homing.p1, homing.p2, homing.p3)]
        recomputed = frame_from_points(*points)
        if not np.allclose(recomputed, r_bc, atol=_FRAME_TOLERANCE):
            return "r_bc does not match the frame recomputed from p1, p2 and p3"
    if zero is not None:
        if zero.frame == "homed" and homing is None:
            return "the zero offset was taken on a homed pose but there is no homing"
        if zero.frame == "raw" and homing is not None:
            return "the zero offset was taken on the raw pose but a homing is present"
        q = zero.orientation
        if abs(math.sqrt(q.w**2 + q.x**2 + q.y**2 + q.z**2) - 1.0) > 1e-6:
            return "the zero orientation is not a unit quaternion"
    return None


class TrackerHoming:
    """Homing and zeroing of one tracker (SPEC 1-4)."""

    def __init__(self, params: HomingParams) -> None:
        self.params = params
        self._state = CalibrationState()
        self._transform = PoseTransform()
        self._sequence: list[Window] = []
        self._averaging: _Averaging | None = None
        self._proposal: Proposal | None = None
        self._accepted = 0

    # --- outputs ---------------------------------------------------------------------

    @property
    def state(self) -> CalibrationState:
        """Homing and zeroing in force."""
        return self._state

    @property
    def home_done(self) -> bool:
        return self._state.homing is not None

    @property
    def zero_done(self) -> bool:
        return self._state.zero is not None

    @property
    def teach_point_order(self) -> int:
        """0 none, 1 P1 stored, 2 P2 stored, 3 homed (SPEC 4)."""
        if self._sequence:
            return len(self._sequence)
        return 3 if self.home_done else 0

    @property
    def waiting_for_avg(self) -> bool:
        return self._averaging is not None

    @property
    def pending(self) -> Pending | None:
        """The averaging in progress, if any."""
        avg = self._averaging
        if avg is None:
            return None
        return Pending(avg.command, avg.point, len(avg.positions), avg.target)

    @property
    def accepted(self) -> int:
        """Samples fed so far."""
        return self._accepted

    # --- samples -----------------------------------------------------------------------

    def feed(self, sample: Sample, now: float) -> tuple[HomedPose, CommandResult | Proposal | None]:
        """The output pose of one accepted sample, and a finished command if this ended one.

        ``stamp``/``seq`` echo the sample's, or fall back to ``now`` and the count of
        accepted samples.
        """
        if self._proposal is not None:
            raise RuntimeError("accept() or refuse() the pending proposal before feeding")
        self._accepted += 1
        position, quat = self._transform.apply(sample.position, sample.orientation)
        quat = quat_normalize(quat)
        rotmat = quat_to_matrix(quat)
        finished: CommandResult | Proposal | None = None
        avg = self._averaging
        if avg is not None:
            if now > avg.deadline:
                finished = self._timeout(avg)
            else:
                avg.positions.append(sample.position)
                avg.quats.append(sample.orientation)
                if len(avg.positions) >= avg.target:
                    finished = self._complete(avg)
        state = self._state
        home_done = state.homing is not None
        pose = HomedPose(  # positional: this runs once per sample
            self._accepted if sample.seq is None else sample.seq,  # seq
            now if sample.stamp is None else sample.stamp,  # stamp
            "homed" if home_done else "raw",  # frame
            position,
            quat,  # orientation
            rotmat,
            matrix_to_zyx_deg(rotmat),  # zyx_deg
            home_done,
            state.zero is not None,  # zero_done
            self.teach_point_order,
            self._averaging is not None,  # waiting_for_avg
        )
        return pose, finished

    def tick(self, now: float) -> CommandResult | None:
        """Fails the averaging in progress once its deadline has passed."""
        avg = self._averaging
        if avg is not None and now > avg.deadline:
            return self._timeout(avg)
        return None

    # --- commands ----------------------------------------------------------------------

    def start_teach(
        self, now: float, samples: int | None = None, timeout_s: float | None = None
    ) -> CommandResult | None:
        """Starts averaging the next point; None when started, else the refusal."""
        point = len(self._sequence) + 1
        return self._start("teach", point, now, samples, timeout_s)

    def start_zero(
        self, now: float, samples: int | None = None, timeout_s: float | None = None
    ) -> CommandResult | None:
        """Starts averaging the zero offset; None when started, else the refusal."""
        return self._start("zero", None, now, samples, timeout_s)

    def reset(self) -> tuple[CommandResult | None, CommandResult]:
        """Forgets homing and zeroing in memory: (the cancelled command's result, reset's)."""
        cancelled = self.cancel("cancelled", "cancelled by reset")
        self._sequence = []
        self._set_state(CalibrationState())
        return cancelled, CommandResult(
            command="reset",
            ok=True,
            message="homing and zeroing cleared in memory; the calibration file is unchanged",
            details=self._flags(),
        )

    def busy(self, command: str) -> CommandResult | None:
        """The ``busy`` refusal of ``command`` while an averaging runs, else None."""
        if self._averaging is None:
            return None
        return error(
            command,
            "busy",
            f"{self._what(self._averaging)} is still averaging; wait for it or reset",
        )

    def load(self, state: CalibrationState) -> CommandResult:
        """Replaces homing and zeroing with a stored state (the file's)."""
        busy = self.busy("load")
        if busy is not None:
            return busy
        problem = check_state(state)
        if problem is not None:
            return error("load", "invalid_file", f"the calibration is inconsistent: {problem}")
        self._sequence = []
        self._set_state(CalibrationState(homing=state.homing, zero=state.zero))
        return CommandResult(
            command="load", ok=True, message="calibration loaded", details=self._flags()
        )

    def cancel(self, code: str, message: str) -> CommandResult | None:
        """Ends the averaging in progress with an error (reset, shutdown)."""
        avg = self._averaging
        if avg is None:
            return None
        self._averaging = None
        return error(avg.command, code, f"{self._what(avg)} {message}")

    def accept(self, proposal: Proposal) -> CommandResult:
        """Applies a proposal once it has been saved."""
        self._check_proposal(proposal)
        if proposal.result.command == "teach":
            self._sequence = []
        self._set_state(proposal.state)
        return proposal.result

    def refuse(self, proposal: Proposal, code: str, message: str) -> CommandResult:
        """Drops a proposal that could not be saved; the state stays as it was."""
        self._check_proposal(proposal)
        return error(proposal.result.command, code, message)

    # --- internals ---------------------------------------------------------------------

    def _start(
        self,
        command: AveragingCommand,
        point: int | None,
        now: float,
        samples: int | None,
        timeout_s: float | None,
    ) -> CommandResult | None:
        busy = self.busy(command)
        if busy is not None:
            return busy
        target = self.params.avg_samples if samples is None else samples
        if not 1 <= target <= MAX_WINDOW:
            return error(command, "bad_request", f"samples must be 1 … {MAX_WINDOW}, not {target}")
        timeout = self.params.avg_timeout_s if timeout_s is None else timeout_s
        if not (math.isfinite(timeout) and timeout > 0.0):
            return error(command, "bad_request", f"timeout must be > 0 s, not {timeout}")
        self._averaging = _Averaging(command, point, target, now + timeout)
        return None

    @staticmethod
    def _what(avg: _Averaging) -> str:
        return f"teach P{avg.point}" if avg.command == "teach" else "zero"

    def _timeout(self, avg: _Averaging) -> CommandResult:
        self._averaging = None
        return error(
            avg.command,
            "timeout",
            f"{self._what(avg)} collected {len(avg.positions)} of {avg.target} samples before its "
            "timeout; is the tracker streaming?",
        )

    def _mean(self, avg: _Averaging) -> _Mean:
        positions = np.array(avg.positions)
        rotations = quats_to_matrices(np.array(avg.quats))
        p_mean = positions.mean(axis=0)
        r_mean = chordal_mean(rotations)
        window = Window(
            position=_vector(p_mean),
            orientation=_quaternion(r_mean),
            samples=len(avg.positions),
            spread_mm=rms_distance(positions, p_mean) * 1000.0,
            spread_deg=rms_angle_deg(rotations, r_mean),
        )
        return _Mean(p_mean, r_mean, window)

    def _complete(self, avg: _Averaging) -> CommandResult | Proposal:
        self._averaging = None
        mean = self._mean(avg)
        window = mean.window
        if window.spread_mm > self.params.max_spread_mm:
            return error(
                avg.command,
                "moved",
                f"the tracker moved during {self._what(avg)}: positions spread "
                f"{window.spread_mm:.2f} mm RMS (limit {self.params.max_spread_mm} mm); "
                "hold it still and try again",
            )
        if window.spread_deg > self.params.max_spread_deg:
            return error(
                avg.command,
                "moved",
                f"the tracker turned during {self._what(avg)}: orientations spread "
                f"{window.spread_deg:.2f} deg RMS (limit {self.params.max_spread_deg} deg); "
                "hold it still and try again",
            )
        try:
            if avg.command == "zero":
                return self._zeroed(mean)
            return self._taught(avg.point or 1, mean)
        except FrameRejected as rejected:
            return error("teach", rejected.code, rejected.message)

    def _window_details(self, window: Window) -> dict[str, Any]:
        return {
            "samples": window.samples,
            "spread_mm": window.spread_mm,
            "spread_deg": window.spread_deg,
            "position_b": window.position.model_dump(),
            "orientation_b": window.orientation.model_dump(),
        }

    def _taught(self, point: int, mean: _Mean) -> CommandResult | Proposal:
        window = mean.window
        if point == 2:
            p1 = vector_array(self._sequence[0].position)
            check_distance(p1, mean.position, "P2", self.params.min_point_distance_m)
        if point < 3:
            self._sequence.append(window)
            return CommandResult(
                command="teach",
                ok=True,
                message=f"P{point} stored; teach P{point + 1} next",
                details={"point": point, **self._window_details(window), **self._flags()},
            )
        p1_w, p2_w = self._sequence
        p1, p2 = vector_array(p1_w.position), vector_array(p2_w.position)
        quality = frame_quality(
            p1,
            p2,
            mean.position,
            self.params.min_point_distance_m,
            self.params.min_axis_angle_deg,
        )
        r_bc = frame_from_points(p1, p2, mean.position)
        homing = Homing(
            p1=p1_w,
            p2=p2_w,
            p3=window,
            r_bc=r_bc.tolist(),
            quality=FrameQualityModel(
                p1_p2_m=quality.p1_p2_m, p1_p3_m=quality.p1_p3_m, angle_deg=quality.angle_deg
            ),
        )
        zero = None
        if self.params.zero_after_home:
            r0 = r_bc.T @ quaternion_matrix(p1_w.orientation)
            zero = ZeroOffset(
                frame="homed",
                position=Vector3(x=0.0, y=0.0, z=0.0),
                orientation=_quaternion(r0),
                samples=p1_w.samples,
                spread_mm=p1_w.spread_mm,
                spread_deg=p1_w.spread_deg,
            )
        state = CalibrationState(homing=homing, zero=zero)
        result = CommandResult(
            command="teach",
            ok=True,
            message="P3 stored; homing done" + (" and zeroed at P1" if zero else ""),
            details={
                "point": 3,
                **self._window_details(window),
                "quality": homing.quality.model_dump(),
                "home_done": True,
                "zero_done": zero is not None,
                "teach_point_order": 3,
            },
        )
        self._proposal = Proposal(state, result)
        return self._proposal

    def _zeroed(self, mean: _Mean) -> Proposal:
        homing = self._state.homing
        if homing is None:
            p0, r0 = mean.position, mean.rotation
        else:
            r_bc = np.array(homing.r_bc)
            p0 = r_bc.T @ (mean.position - vector_array(homing.p1.position))
            r0 = r_bc.T @ mean.rotation
        window = mean.window
        zero = ZeroOffset(
            frame="raw" if homing is None else "homed",
            position=_vector(p0),
            orientation=_quaternion(r0),
            samples=window.samples,
            spread_mm=window.spread_mm,
            spread_deg=window.spread_deg,
        )
        result = CommandResult(
            command="zero",
            ok=True,
            message="zeroed " + ("on the homed pose" if homing else "on the raw pose"),
            details={
                "samples": window.samples,
                "spread_mm": window.spread_mm,
                "spread_deg": window.spread_deg,
                "p0": zero.position.model_dump(),
                "r0": zero.orientation.model_dump(),
                "home_done": homing is not None,
                "zero_done": True,
                "teach_point_order": self.teach_point_order,
            },
        )
        self._proposal = Proposal(CalibrationState(homing=homing, zero=zero), result)
        return self._proposal

    def _check_proposal(self, proposal: Proposal) -> None:
        if proposal is not self._proposal:
            raise RuntimeError("not the pending proposal")
        self._proposal = None

    def _set_state(self, state: CalibrationState) -> None:
        self._state = state
        self._transform = _transform_for(state)

    def _flags(self) -> dict[str, Any]:
        return {
            "home_done": self.home_done,
            "zero_done": self.zero_done,
            "teach_point_order": self.teach_point_order,
        }
