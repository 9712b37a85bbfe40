"""The TrackerHoming state machine (contract §4): sans-I/O, one instance per tracker.

It takes accepted raw samples and commands and returns the block's outputs and each
command's result (a contract model: the reply without ``tracker``). Time is injected
(``now``, seconds on any monotonic clock); nothing here reads a clock, a file or a socket.

The machine is always in one :class:`Phase`: idle, averaging a window (teach Pn, zero or
verify), or holding a proposal. A completed homing (P3) or zeroing is returned as a
:class:`Proposal`: the caller persists ``proposal.state`` and then calls :meth:`accept`, or
:meth:`refuse` when saving failed, so that the state in memory never gets ahead of the file.
While a proposal is pending, every other entry point raises :class:`ProposalPending`: the
caller must resolve it first (in the same critical section).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Literal, NamedTuple, TypedDict

import numpy as np

from ..contract.calibration import (
    AnyHoming,
    CalibrationState,
    FitPoint,
    FittedHoming,
    Homing,
    Window,
    ZeroOffset,
)
from ..contract.calibration import ReferencePose as StoredReference
from ..contract.params import MAX_PIVOT_WINDOW, MAX_WINDOW, HomingParams
from ..contract.payloads import (
    CancelResult,
    CommandFailure,
    CommandResult,
    ErrorCode,
    FitResult,
    LoadResult,
    LoadRevisionResult,
    PivotResult,
    Quaternion,
    ResetResult,
    TeachAtResult,
    TeachHomedResult,
    TeachPointResult,
    ToolOffset,
    ToolResult,
    Vector3,
    VerifyResult,
    ZeroResult,
)
from .averaging import WindowMean, average
from .fitting import (
    MAX_FIT_POINTS,
    FitRejected,
    check_spread,
    fit_frame,
    fit_quality,
    fit_uncertainty,
)
from .geometry import FrameRejected, PoseTransform, check_distance, frame_from_points, frame_quality
from .pivot import MAX_TIP_OFFSET_M, solve_pivot, tip_position
from .reference import (
    BaseChange,
    ReferencePose,
    beyond_limits,
    carry_point,
    compensated_homing,
    drift,
)
from .rotations import (
    FloatArray,
    Mat3,
    Quat,
    Vec3,
    matrix_to_quat,
    matrix_to_zyx_deg,
    quat_normalize,
    quat_to_matrix,
)
from .samples import Sample
from .uncertainty import frame_uncertainty
from .validation import MAX_ABS_ZERO_OFFSET_M, check_state

AveragingCommand = Literal["teach", "zero", "verify", "pivot"]


class Phase(Enum):
    """Where the machine is: every entry point checks it in :meth:`TrackerHoming._enter`."""

    IDLE = "idle"
    AVERAGING = "averaging"
    PROPOSAL = "proposal"


class ProposalPending(RuntimeError):
    """An entry point was called while a proposal waits for accept() or refuse()."""


def failure(command: str, code: ErrorCode, message: str) -> CommandFailure:
    """An error result."""
    return CommandFailure(ok=False, command=command, error=code, message=message)


@dataclass(frozen=True)
class Proposal:
    """A completed homing, zeroing, pivot calibration or tool clearing that takes effect once
    saved."""

    state: CalibrationState
    result: (
        TeachHomedResult | ZeroResult | PivotResult | ToolResult | FitResult | LoadRevisionResult
    )


@dataclass(frozen=True)
class Pending:
    """The averaging in progress: which command, which point, how far."""

    command: AveragingCommand
    point: int | None
    collected: int
    target: int


@dataclass(frozen=True)
class VerifyTarget:
    """What a verify compares with: taught point ``point`` (1-3), or ``expected_c`` in F_c [m]."""

    point: Literal[1, 2, 3] | None = None
    expected_c: Vec3 | None = None


class _Flags(TypedDict):
    home_done: bool
    zero_done: bool
    teach_point_order: int


class _Spread(TypedDict):
    spread_mm: float
    spread_deg: float
    rms_mm: float
    rms_deg: float


class _WindowFields(_Spread):
    samples: int


class OutputPose:
    """The block's outputs for one accepted sample (positions [m], angles [deg])."""

    __slots__ = (
        "frame",
        "frame_valid",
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
        frame_valid: bool,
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
        self.frame_valid = frame_valid


class OutputState(NamedTuple):
    """The transform and the flags of the output poses while no window averages (equal
    tuples: equal poses for equal samples)."""

    transform: PoseTransform
    home_done: bool
    zero_done: bool
    teach_point_order: int
    frame_valid: bool


ReferenceProvider = Callable[[], StoredReference | str]
"""Gives the reference tracker's averaged raw pose when a taught point completes, or a
sentence saying why there is none (lost, window not full)."""


class _Averaging:
    """Samples collected for one window, in F_b."""

    __slots__ = ("at_c", "command", "deadline", "point", "positions", "quats", "target", "verify")

    def __init__(
        self,
        command: AveragingCommand,
        target: int,
        deadline: float,
        point: int | None,
        verify: VerifyTarget | None,
        at_c: Vec3 | None = None,
    ) -> None:
        self.command: AveragingCommand = command
        self.at_c = at_c
        """For ``teach?at``: the point's known position in F_c [m]."""
        self.target = target
        self.deadline = deadline
        self.point = point
        self.verify = verify
        self.positions: list[Vec3] = []
        self.quats: list[Quat] = []

    def what(self) -> str:
        """``teach P2``, ``zero``, ``verify P1``, ``verify`` (of an expected point) or
        ``teach at (x, y, z)``."""
        if self.at_c is not None:
            return "teach at ({:g}, {:g}, {:g})".format(*self.at_c)
        return self.command if self.point is None else f"{self.command} P{self.point}"


def _frame_of(homing: AnyHoming, change: BaseChange | None) -> tuple[FloatArray, FloatArray]:
    """``(R_bc, O_c)`` of a homing, carried through a change of F_b when there is one."""
    r_bc = np.array(homing.r_bc, dtype=np.float64)
    p1 = np.array(homing.origin.as_tuple())
    return (r_bc, p1) if change is None else compensated_homing(r_bc, p1, change)


def _transform_for(state: CalibrationState, change: BaseChange | None) -> PoseTransform:
    homing, zero = state.homing, state.zero
    r_bc, p1 = (None, None) if homing is None else _frame_of(homing, change)
    p0 = None if zero is None else np.array(zero.position.as_tuple())
    r0 = None if zero is None else np.array(quat_to_matrix(zero.orientation.wxyz()))
    return PoseTransform(r_bc=r_bc, p1=p1, p0=p0, r0=r0)


def _reference_pose(stored: StoredReference) -> ReferencePose:
    """A stored reference pose as arrays: p_b [m] and R_b,ref."""
    rotation = np.array(quat_to_matrix(stored.orientation.wxyz()))
    return ReferencePose(np.array(stored.position.as_tuple()), rotation)


def _quaternion(r: FloatArray) -> Quaternion:
    return Quaternion.of_wxyz(matrix_to_quat(r))


class TrackerHoming:
    """Homing, zeroing and verifying of one tracker (contract §1-4)."""

    def __init__(self, params: HomingParams, reference: ReferenceProvider | None = None) -> None:
        self.params = params
        self.frame_valid = True
        """Copied into every output pose; the owner sets it from a reference tracker."""
        self._reference = reference
        self._state = CalibrationState()
        self._change: BaseChange | None = None
        self._transform = PoseTransform()
        self._tip: Vec3 | None = None
        """t_tr of the tool in force [m] (every position is the tip's), or None."""
        self._sequence: list[Window] = []
        self._sequence_reference: StoredReference | None = None
        """The reference tracker's pose at P1 of the sequence being taught (contract §9)."""
        self._averaging: _Averaging | None = None
        self._proposal: Proposal | None = None
        self._accepted = 0
        self._fit_points: list[FitPoint] = []
        """The points of known position recorded for ``fit`` (contract §10)."""
        self._fit_reference: StoredReference | None = None
        """The reference tracker's pose at the first of them."""

    # --- outputs ---------------------------------------------------------------------

    @property
    def phase(self) -> Phase:
        if self._proposal is not None:
            return Phase.PROPOSAL
        return Phase.IDLE if self._averaging is None else Phase.AVERAGING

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
        """0 none, 1 P1 stored, 2 P2 stored, 3 homed (contract §4)."""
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

    def feed(
        self, sample: Sample, now: float
    ) -> tuple[OutputPose, CommandResult | Proposal | None]:
        """The output pose of one accepted sample, and a finished command if this ended one.

        ``stamp``/``seq`` echo the sample's, or fall back to ``now`` and the count of
        accepted samples.
        """
        if self._proposal is not None:
            raise ProposalPending("accept() or refuse() the pending proposal before feeding")
        self._accepted += 1
        tip = self._tip
        p_b = (
            sample.position
            if tip is None
            else tip_position(sample.position, sample.orientation, tip)
        )
        position, quat = self._transform.apply(p_b, sample.orientation)
        quat = quat_normalize(quat)
        rotmat = quat_to_matrix(quat)
        finished: CommandResult | Proposal | None = None
        avg = self._averaging
        if avg is not None:
            if now > avg.deadline:
                finished = self._timeout(avg)
            else:  # a pivot solves for the tip: it collects the tracker origin
                avg.positions.append(sample.position if avg.command == "pivot" else p_b)
                avg.quats.append(sample.orientation)
                if len(avg.positions) >= avg.target:
                    finished = self._complete(avg)
        state = self._state
        home_done = state.homing is not None
        pose = OutputPose(  # positional: this runs once per sample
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
            self.frame_valid,
        )
        return pose, finished

    def output_state(self) -> OutputState | None:
        """What the output pose of the next sample depends on, when it depends on nothing else:
        None while a window averages or a proposal waits, and while a tool tip is in force (the
        native kernel knows no tool: then every sample goes to :meth:`feed`)."""
        if self._averaging is not None or self._proposal is not None or self._tip is not None:
            return None
        state = self._state
        return OutputState(
            self._transform,
            state.homing is not None,
            state.zero is not None,
            self.teach_point_order,
            self.frame_valid,
        )

    def count_homed_elsewhere(self) -> None:
        """Counts one sample whose output pose was computed from :meth:`output_state` outside
        (the native kernel), in place of :meth:`feed`."""
        if self._averaging is not None or self._proposal is not None:
            raise RuntimeError("a sample homed elsewhere while a window or proposal is open")
        self._accepted += 1

    def tick(self, now: float) -> CommandFailure | None:
        """Fails the averaging in progress once its deadline has passed."""
        self._enter("tick")
        avg = self._averaging
        if avg is not None and now > avg.deadline:
            return self._timeout(avg)
        return None

    # --- commands ----------------------------------------------------------------------

    def start_teach(
        self, now: float, samples: int | None = None, timeout_s: float | None = None
    ) -> CommandFailure | None:
        """Starts averaging the next point; None when started, else the refusal."""
        return self._start("teach", now, samples, timeout_s, point=len(self._sequence) + 1)

    def start_zero(
        self, now: float, samples: int | None = None, timeout_s: float | None = None
    ) -> CommandFailure | None:
        """Starts averaging the zero offset; None when started, else the refusal."""
        return self._start("zero", now, samples, timeout_s)

    def start_verify(
        self,
        now: float,
        target: VerifyTarget,
        samples: int | None = None,
        timeout_s: float | None = None,
    ) -> CommandFailure | None:
        """Starts averaging a window to compare with a taught point or an expected one."""
        busy = self._enter("verify", idle=True)
        if busy is not None:
            return busy
        if self._state.homing is None:
            return failure("verify", "not_homed", "verify needs a homing; teach P1, P2, P3 first")
        if (target.point is None) == (target.expected_c is None):
            return failure("verify", "bad_request", "verify needs a point (1, 2, 3) or expected")
        if target.expected_c is not None and not _within_reach(target.expected_c):
            shown = ", ".join(f"{v:g}" for v in target.expected_c)
            return failure(
                "verify",
                "bad_request",
                f"expected must be finite numbers within ±{MAX_ABS_ZERO_OFFSET_M:.4g} m (no homed "
                f"point is farther from P1), not ({shown}) m",
            )
        return self._start("verify", now, samples, timeout_s, point=target.point, verify=target)

    def start_teach_at(
        self,
        now: float,
        at_c: Vec3,
        samples: int | None = None,
        timeout_s: float | None = None,
    ) -> CommandFailure | None:
        """Starts averaging a point whose position in F_c is ``at_c`` [m], recorded for
        :meth:`fit`; None when started, else the refusal."""
        busy = self._enter("teach", idle=True)
        if busy is not None:
            return busy
        if len(self._fit_points) >= MAX_FIT_POINTS:
            return failure(
                "teach",
                "too_many_points",
                f"{MAX_FIT_POINTS} points are recorded, the most a fit takes: fit, drop one "
                "(fit --drop N) or reset",
            )
        if not _within_reach(at_c):
            shown = ", ".join(f"{v:g}" for v in at_c)
            return failure(
                "teach",
                "bad_request",
                f"at must be finite numbers within ±{MAX_ABS_ZERO_OFFSET_M:.4g} m, not ({shown})",
            )
        started = self._start("teach", now, samples, timeout_s)
        if started is None:
            assert self._averaging is not None
            self._averaging.at_c = at_c
        return started

    def fit(self, drop: int | None = None) -> Proposal | CommandFailure:
        """Fits the frame to the recorded points (without point ``drop``, numbered from 1,
        which is then forgotten once the fit is saved): a proposal, or the refusal."""
        busy = self._enter("fit", idle=True)
        if busy is not None:
            return busy
        points = list(self._fit_points)
        if drop is not None:
            if not 1 <= drop <= len(points):
                return failure(
                    "fit",
                    "bad_request",
                    f"drop must be a recorded point, 1 … {len(points)}, not {drop}",
                )
            del points[drop - 1]
        params = self.params
        at_c = np.array([p.at_c.as_tuple() for p in points], dtype=np.float64).reshape(-1, 3)
        try:
            check_spread(at_c, params.min_point_distance_m, params.min_axis_angle_deg)
        except FitRejected as rejected:
            return failure("fit", rejected.code, rejected.message)
        measured = np.array([p.window.position.as_tuple() for p in points], dtype=np.float64)
        fitted = fit_frame(at_c, measured)
        quality = fit_quality(
            at_c,
            measured,
            fitted.residuals_mm,
            params.fit_outlier_mm,
            params.min_point_distance_m,
            params.min_axis_angle_deg,
        )
        covariances = [p.window.mean_covariance_m2 for p in points]
        uncertainty = (
            fit_uncertainty(at_c, fitted.r_bc, [np.array(c) for c in covariances])
            if all(c is not None for c in covariances)
            else None
        )
        homing = FittedHoming(
            method="fitted",
            points=points,
            origin=Vector3.of(fitted.origin),
            r_bc=fitted.r_bc.tolist(),
            quality=quality,
            uncertainty=uncertainty,
            reference=self._fit_reference,
            parameters=params,
        )
        zero = self._zero_after_home(fitted.r_bc, points[0].window)
        outliers = ", ".join(str(k) for k in quality.outliers)
        message = (
            f"frame fitted to {len(points)} points: RMS {quality.rms_mm:.2f} mm, worst point "
            f"{quality.worst_point} ({max(quality.residuals_mm):.2f} mm)"
            + (f"; outliers over {params.fit_outlier_mm:g} mm: {outliers}" if outliers else "")
            + (f"; point {drop} dropped, the points after it are renumbered" if drop else "")
        )
        result = FitResult(
            ok=True,
            command="fit",
            message=message,
            points=len(points),
            dropped=drop,
            **quality.model_dump(),
            uncertainty=uncertainty,
            home_done=True,
            zero_done=zero is not None,
            teach_point_order=3,
        )
        state = CalibrationState(homing=homing, zero=zero, tool=self._state.tool)
        self._proposal = Proposal(state, result)
        return self._proposal

    def restore(self, state: CalibrationState, revision: int) -> Proposal | CommandFailure:
        """Proposes a saved state of the history (revision ``revision``) to be saved again and
        put in force, as a teach or a zero is; the refusal when it is not valid now."""
        busy = self._enter("load", idle=True)
        if busy is not None:
            return busy
        problem = check_state(state, self.params)
        if problem is not None:
            return failure(
                "load", "invalid_file", f"revision {revision} is not valid now: {problem}"
            )
        restored = CalibrationState(homing=state.homing, zero=state.zero, tool=state.tool)
        result = LoadRevisionResult(
            ok=True,
            command="load",
            message=f"revision {revision} restored and saved as a new revision",
            revision=revision,
            home_done=restored.homing is not None,
            zero_done=restored.zero is not None,
            teach_point_order=3 if restored.homing is not None else 0,
        )
        self._proposal = Proposal(restored, result)
        return self._proposal

    def reset(self) -> tuple[CommandFailure | None, ResetResult]:
        """Forgets homing and zeroing in memory: (the cancelled averaging's result, reset's)."""
        self._enter("reset")
        ended = self._end_averaging("cancelled", "was cancelled by reset")
        self._clear_sequence()
        self._adopt_points(None)
        self._set_state(CalibrationState(tool=self._state.tool))  # reset keeps the tool
        return ended, ResetResult(
            ok=True,
            command="reset",
            message="homing and zeroing cleared in memory; the calibration file is unchanged",
            **self._flags(),
        )

    def cancel(self) -> tuple[CommandFailure | None, CancelResult]:
        """Ends the averaging in progress (its holder gets ``cancelled``); a no-op when idle."""
        self._enter("cancel")
        avg = self._averaging
        what = None if avg is None else avg.what()
        ended = self._end_averaging("cancelled", "was cancelled")
        message = f"{what} cancelled" if what else "nothing to cancel"
        return ended, CancelResult(
            ok=True, command="cancel", message=message, cancelled=what, **self._flags()
        )

    def abort(self, code: ErrorCode, message: str) -> CommandFailure | None:
        """Ends the averaging in progress with an error (e.g. the service is stopping)."""
        self._enter("abort")
        return self._end_averaging(code, message)

    def busy(self, command: str) -> CommandFailure | None:
        """The ``busy`` refusal of ``command`` while a window is averaging, else None."""
        return self._enter(command, idle=True)

    def load(
        self, state: CalibrationState, params: HomingParams | None = None
    ) -> LoadResult | CommandFailure:
        """Replaces homing and zeroing with a stored state (the file's, saved with ``params``;
        default: the parameters in force)."""
        busy = self._enter("load", idle=True)
        if busy is not None:
            return busy
        problem = check_state(state, params or self.params)
        if problem is not None:
            return failure("load", "invalid_file", f"the calibration is inconsistent: {problem}")
        self._clear_sequence()
        self._set_state(CalibrationState(homing=state.homing, zero=state.zero, tool=state.tool))
        self._adopt_points(state.homing)
        return LoadResult(ok=True, command="load", message="calibration loaded", **self._flags())

    @property
    def stored_reference(self) -> ReferencePose | None:
        """The reference tracker's pose recorded with the homing in force, if any."""
        homing = self._state.homing
        if homing is None or homing.reference is None:
            return None
        return _reference_pose(homing.reference)

    def compensate(self, change: BaseChange | None) -> None:
        """Carries the homing through a change of F_b measured by a reference tracker (None:
        no correction); the outputs of the next sample on use it."""
        self._change = change
        self._transform = _transform_for(self._state, change)

    def accept(
        self, proposal: Proposal
    ) -> TeachHomedResult | ZeroResult | PivotResult | ToolResult | FitResult | LoadRevisionResult:
        """Applies a proposal once it has been saved."""
        self._resolve(proposal)
        # a new frame, or points taught with another tip; a fit keeps the three-point sequence
        if proposal.result.command not in ("zero", "fit"):
            self._clear_sequence()
        if proposal.result.command in ("teach", "fit", "load"):
            self._adopt_points(proposal.state.homing)
        self._set_state(proposal.state)
        return proposal.result

    def refuse(self, proposal: Proposal, code: ErrorCode, message: str) -> CommandFailure:
        """Drops a proposal that could not be saved; the state stays as it was."""
        self._resolve(proposal)
        return failure(proposal.result.command, code, message)

    # --- the tool tip (contract §10) -----------------------------------------------------

    @property
    def tool(self) -> ToolOffset | None:
        """The tool tip in force, or None (positions are the tracker origin's)."""
        return self._state.tool

    def start_pivot(
        self, now: float, samples: int | None = None, timeout_s: float | None = None
    ) -> CommandFailure | None:
        """Starts collecting a pivot window (the tip rests in a divot, the tracker turns
        about it); None when started, else the refusal."""
        target = self.params.pivot_samples if samples is None else samples
        if not 10 <= target <= MAX_PIVOT_WINDOW:
            return failure(
                "pivot", "bad_request", f"samples must be 10 … {MAX_PIVOT_WINDOW}, not {target}"
            )
        return self._start("pivot", now, target, timeout_s)

    def tool_result(self) -> ToolResult:
        """``cmd/tool`` (get): the tool in force."""
        self._enter("tool")
        tool = self._state.tool
        if tool is None:
            message = "no tool: positions are the tracker origin's"
        else:
            t = tool.tip_offset_m
            message = (
                f"tool tip at ({t.x * 1000:.2f}, {t.y * 1000:.2f}, {t.z * 1000:.2f}) mm in the "
                f"tracker frame (pivot RMS {tool.rms_mm:.3f} mm)"
            )
        return ToolResult(ok=True, command="tool", message=message, tool=tool, cleared=False)

    def clear_tool(self) -> Proposal | ToolResult | CommandFailure:
        """``cmd/tool`` with ``{"clear": true}``: a proposal without the tool (saved, then
        accepted), the no-op result when there is none, or ``busy`` while a window averages."""
        busy = self._enter("tool", idle=True)
        if busy is not None:
            return busy
        if self._state.tool is None:
            return ToolResult(
                ok=True, command="tool", message="no tool to clear", tool=None, cleared=False
            )
        state = self._state.model_copy(update={"tool": None})
        result = ToolResult(
            ok=True,
            command="tool",
            message="tool cleared: positions are the tracker origin's again"
            + self._retake_advice(),
            tool=None,
            cleared=True,
        )
        self._proposal = Proposal(state, result)
        return self._proposal

    def _pivoted(self, avg: _Averaging) -> Proposal | CommandFailure:
        """The tool tip of a full pivot window, refused with too little rotation, a large
        residual or an implausible tip."""
        quats = np.array(avg.quats)
        quats /= np.linalg.norm(quats, axis=1, keepdims=True)
        rotations = np.array([quat_to_matrix(tuple(q)) for q in quats])
        solution = solve_pivot(np.array(avg.positions), rotations)
        limits = self.params
        if solution.rotation_range_deg < limits.pivot_min_rotation_deg:
            return failure(
                "pivot",
                "too_little_rotation",
                f"the tracker turned through {solution.rotation_range_deg:.1f} deg during the "
                f"pivot; it needs at least {limits.pivot_min_rotation_deg:g} deg: keep the tip in "
                "the divot and tilt the tracker further, in more than one direction",
            )
        if solution.rms_mm > limits.pivot_max_rms_mm:
            return failure(
                "pivot",
                "pivot_residual",
                f"the pivot residual is {solution.rms_mm:.2f} mm RMS (limit "
                f"{limits.pivot_max_rms_mm:g} mm): the tip slid in the divot or the tracking was "
                "noisy; hold the tip still in the divot and try again",
            )
        tip_m = float(np.linalg.norm(solution.tip_offset_tr))
        if tip_m > MAX_TIP_OFFSET_M:
            return failure(
                "pivot",
                "pivot_residual",
                f"the tip found is {tip_m:.2f} m from the tracker, more than "
                f"{MAX_TIP_OFFSET_M:g} m: the window does not pin a tip down; try again",
            )
        tool = ToolOffset(
            tip_offset_m=Vector3.of(solution.tip_offset_tr),
            pivot_b=Vector3.of(solution.pivot_b),
            rms_mm=solution.rms_mm,
            rotation_range_deg=min(180.0, solution.rotation_range_deg),
            samples=len(avg.positions),
        )
        t = tool.tip_offset_m
        result = PivotResult(
            ok=True,
            command="pivot",
            message=f"tool tip at ({t.x * 1000:.2f}, {t.y * 1000:.2f}, {t.z * 1000:.2f}) mm in "
            f"the tracker frame, {tool.rms_mm:.3f} mm RMS over "
            f"{tool.rotation_range_deg:.1f} deg of rotation; every position is now the tip's"
            + self._retake_advice(),
            **tool.model_dump(),
        )
        self._proposal = Proposal(self._state.model_copy(update={"tool": tool}), result)
        return self._proposal

    def _retake_advice(self) -> str:
        """What a change of tool leaves behind: a homing or zero taken with the other tip."""
        taken = [
            name
            for name, there in (
                ("homing", self.home_done),
                ("zero", self.zero_done),
                ("points taught so far", bool(self._sequence)),
            )
            if there
        ]
        if not taken:
            return ""
        return f"; the {' and '.join(taken)} were taken with the other tip: take them again"

    # --- internals ---------------------------------------------------------------------

    def _enter(self, command: str, *, idle: bool = False) -> CommandFailure | None:
        """The one phase check of every entry point: a pending proposal is a caller's bug;
        ``idle`` entry points are refused ``busy`` while a window averages."""
        if self._proposal is not None:
            raise ProposalPending(f"{command}: accept() or refuse() the pending proposal first")
        avg = self._averaging
        if idle and avg is not None:
            return failure(
                command, "busy", f"{avg.what()} is still averaging; wait for it or cancel it"
            )
        return None

    def _start(
        self,
        command: AveragingCommand,
        now: float,
        samples: int | None,
        timeout_s: float | None,
        *,
        point: int | None = None,
        verify: VerifyTarget | None = None,
    ) -> CommandFailure | None:
        busy = self._enter(command, idle=True)
        if busy is not None:
            return busy
        target = self.params.avg_samples if samples is None else samples
        if not 1 <= target <= MAX_WINDOW:
            return failure(
                command, "bad_request", f"samples must be 1 … {MAX_WINDOW}, not {target}"
            )
        timeout = self.params.avg_timeout_s if timeout_s is None else timeout_s
        if not (math.isfinite(timeout) and 0.0 < timeout <= 3600.0):
            return failure(
                command, "bad_request", f"timeout must be > 0 and ≤ 3600 s, not {timeout}"
            )
        self._averaging = _Averaging(command, target, now + timeout, point, verify)
        return None

    def _end_averaging(self, code: ErrorCode, message: str) -> CommandFailure | None:
        avg = self._averaging
        if avg is None:
            return None
        self._averaging = None
        return failure(avg.command, code, f"{avg.what()} {message}")

    def _timeout(self, avg: _Averaging) -> CommandFailure:
        self._averaging = None
        return failure(
            avg.command,
            "timeout",
            f"{avg.what()} collected {len(avg.positions)} of {avg.target} samples before its "
            "timeout; is the tracker streaming?",
        )

    def _complete(self, avg: _Averaging) -> CommandResult | Proposal:
        """The result of a full window; it always has one, so its caller always gets a reply."""
        self._averaging = None
        try:
            return self._judge_window(avg)
        except (ArithmeticError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
            return failure(
                avg.command,
                "internal",
                f"{avg.what()} failed: {type(exc).__name__}: {str(exc)[:200]}; nothing changed",
            )

    def _judge_window(self, avg: _Averaging) -> CommandResult | Proposal:
        if avg.command == "pivot":  # the tracker turns on purpose: no spread rule
            return self._pivoted(avg)
        mean = average(avg.positions, avg.quats)
        window = mean.window
        limits = self.params
        if window.spread_mm > limits.max_spread_mm:
            return failure(
                avg.command,
                "moved",
                f"the tracker moved during {avg.what()}: a position lay {window.spread_mm:.2f} mm "
                f"from the window's mean (limit {limits.max_spread_mm:g} mm, RMS "
                f"{window.rms_mm:.2f} mm); hold it still and try again",
            )
        if window.spread_deg > limits.max_spread_deg:
            return failure(
                avg.command,
                "moved",
                f"the tracker turned during {avg.what()}: an orientation lay "
                f"{window.spread_deg:.2f} deg from the window's mean (limit "
                f"{limits.max_spread_deg:g} deg, RMS {window.rms_deg:.2f} deg); hold it still and "
                "try again",
            )
        if avg.command == "zero":
            return self._zeroed(mean)
        if avg.command == "verify":
            assert avg.verify is not None
            return self._verified(avg.verify, mean)
        if avg.at_c is not None:
            return self._recorded_at(avg.at_c, mean)
        try:
            return self._taught(avg.point or 1, mean)
        except FrameRejected as rejected:
            return failure("teach", rejected.code, rejected.message)

    def _zero_after_home(self, r_bc: FloatArray, first: Window) -> ZeroOffset | None:
        """With ``zero_after_home``: the zero at the first point's orientation (p0 = 0)."""
        if not self.params.zero_after_home:
            return None
        r0 = r_bc.T @ np.array(quat_to_matrix(first.orientation.wxyz()))
        return ZeroOffset(
            frame="homed",
            position=Vector3(x=0.0, y=0.0, z=0.0),
            orientation=_quaternion(r0),
            **_window_fields(first),
        )

    def _adopt_points(self, homing: AnyHoming | None) -> None:
        """The recorded points become those of ``homing`` (a fitted one's, else none)."""
        self._fit_points = list(homing.points) if isinstance(homing, FittedHoming) else []
        self._fit_reference = homing.reference if isinstance(homing, FittedHoming) else None

    def _recorded_at(self, at_c: Vec3, mean: WindowMean) -> TeachAtResult | CommandFailure:
        """Records a point of known position ``at_c`` [m, F_c] measured at ``mean``."""
        number = len(self._fit_points) + 1
        reference = self._reference_at_fit_point(number)
        if isinstance(reference, CommandFailure):
            return reference
        window = mean.window
        self._fit_points = [*self._fit_points, FitPoint(at_c=Vector3.of(at_c), window=window)]
        self._fit_reference = self._fit_reference or reference
        more = "fit next" if number >= 3 else f"teach {3 - number} more before fit"
        return TeachAtResult(
            ok=True,
            command="teach",
            message=f"point {number} at ({at_c[0]:g}, {at_c[1]:g}, {at_c[2]:g}) m recorded; {more}",
            fit_point=number,
            at_c=Vector3.of(at_c),
            fit_points=number,
            **_window_fields(window),
            position_b=window.position,
            orientation_b=window.orientation,
            **self._flags(),
        )

    def _reference_at_fit_point(self, number: int) -> StoredReference | CommandFailure | None:
        """The reference tracker's pose at recorded point ``number``, or the refusal as for a
        three-point teach (it moved since the first point: the points are discarded)."""
        if self._reference is None:
            return None
        reading = self._reference()
        if isinstance(reading, str):
            return failure(
                "teach",
                "reference_lost",
                f"point {number} refused: {reading}; bring it into view and teach it again",
            )
        first = self._fit_reference
        if first is None:
            return reading
        drift_mm, drift_deg = drift(_reference_pose(first), _reference_pose(reading))
        limits = self.params
        if not beyond_limits(
            drift_mm, drift_deg, limits.reference_drift_mm, limits.reference_drift_deg
        ):
            return reading
        self._adopt_points(None)
        return failure(
            "teach",
            "reference_moved",
            f"point {number} refused: the reference tracker {reading.tracker} moved "
            f"{drift_mm:.1f} mm / {drift_deg:.2f} deg since the first point: the base stations "
            "moved, so the recorded points are discarded; teach them again",
        )

    def _clear_sequence(self) -> None:
        self._sequence = []
        self._sequence_reference = None

    def _reference_at(self, point: int) -> StoredReference | CommandFailure | None:
        """The reference tracker's pose for taught point ``point`` (None: no reference is
        configured), or the refusal: ``reference_lost`` when it is not tracked now,
        ``reference_moved`` when it moved from where it was at P1 by a drift limit or more
        (the base moved during the teach: the sequence is discarded)."""
        if self._reference is None:
            return None
        reading = self._reference()
        if isinstance(reading, str):
            return failure(
                "teach",
                "reference_lost",
                f"P{point} refused: {reading}; the reference is recorded at every point, so "
                f"that a base station moved during the teach is seen: bring it into view and "
                f"teach P{point} again",
            )
        first = self._sequence_reference
        if point == 1 or first is None:
            return reading
        drift_mm, drift_deg = drift(_reference_pose(first), _reference_pose(reading))
        limits = self.params
        if not beyond_limits(
            drift_mm, drift_deg, limits.reference_drift_mm, limits.reference_drift_deg
        ):
            return reading
        self._clear_sequence()
        return failure(
            "teach",
            "reference_moved",
            f"P{point} refused: the reference tracker {reading.tracker} moved {drift_mm:.1f} mm "
            f"/ {drift_deg:.2f} deg since P1 (limits {limits.reference_drift_mm:g} mm / "
            f"{limits.reference_drift_deg:g} deg): the base stations moved during the teach, so "
            "the points taught so far are discarded; teach again from P1",
        )

    def _taught(self, point: int, mean: WindowMean) -> TeachPointResult | CommandFailure | Proposal:
        window = mean.window
        reference = self._reference_at(point)
        if isinstance(reference, CommandFailure):
            return reference
        if point == 2:
            p1 = np.array(self._sequence[0].position.as_tuple())
            check_distance(p1, mean.position, "P2", self.params.min_point_distance_m)
        if point < 3:
            if point == 1:
                self._sequence_reference = reference
            self._sequence.append(window)
            return TeachPointResult(
                ok=True,
                command="teach",
                message=f"P{point} stored; teach P{point + 1} next",
                point=1 if point == 1 else 2,
                **_window_fields(window),
                position_b=window.position,
                orientation_b=window.orientation,
                **self._flags(),
            )
        p1_w, p2_w = self._sequence
        p1, p2 = np.array(p1_w.position.as_tuple()), np.array(p2_w.position.as_tuple())
        params = self.params
        quality = frame_quality(
            p1, p2, mean.position, params.min_point_distance_m, params.min_axis_angle_deg
        )
        r_bc = frame_from_points(p1, p2, mean.position)
        covariances = [w.mean_covariance_m2 for w in (p1_w, p2_w, window)]
        uncertainty = (
            frame_uncertainty(p1, p2, mean.position, *(np.array(c) for c in covariances))
            if all(c is not None for c in covariances)
            else None
        )
        homing = Homing(
            p1=p1_w,
            p2=p2_w,
            p3=window,
            r_bc=r_bc.tolist(),
            quality=quality,
            uncertainty=uncertainty,
            reference=reference,
            parameters=params,
        )
        zero = self._zero_after_home(r_bc, p1_w)
        result = TeachHomedResult(
            ok=True,
            command="teach",
            message="P3 stored; homing done" + (" and zeroed at P1" if zero else ""),
            point=3,
            **_window_fields(window),
            position_b=window.position,
            orientation_b=window.orientation,
            quality=quality,
            uncertainty=uncertainty,
            home_done=True,
            zero_done=zero is not None,
            teach_point_order=3,
        )
        self._proposal = Proposal(
            CalibrationState(homing=homing, zero=zero, tool=self._state.tool), result
        )
        return self._proposal

    def _zeroed(self, mean: WindowMean) -> Proposal | CommandFailure:
        homing = self._state.homing
        if homing is not None and not self.frame_valid:
            return failure(
                "zero",
                "frame_drift",
                "zero refused: the homed frame is not valid now (the reference tracker says the "
                "base moved, or it is lost), so the offset would be taken in a wrong frame; put "
                "the base back or home again, then zero",
            )
        if homing is None:
            p0, r0 = mean.position, mean.rotation
        else:
            r_bc, p1 = _frame_of(homing, self._change)
            p0 = r_bc.T @ (mean.position - p1)
            r0 = r_bc.T @ mean.rotation
        window = mean.window
        zero = ZeroOffset(
            frame="raw" if homing is None else "homed",
            position=Vector3.of(p0),
            orientation=_quaternion(r0),
            **_window_fields(window),
        )
        result = ZeroResult(
            ok=True,
            command="zero",
            message="zeroed " + ("on the homed pose" if homing else "on the raw pose"),
            **_window_fields(window),
            p0=zero.position,
            r0=zero.orientation,
            home_done=homing is not None,
            zero_done=True,
            teach_point_order=self.teach_point_order,
        )
        self._proposal = Proposal(
            CalibrationState(homing=homing, zero=zero, tool=self._state.tool), result
        )
        return self._proposal

    def _verified(self, target: VerifyTarget, mean: WindowMean) -> VerifyResult:
        homing = self._state.homing
        assert homing is not None  # verify starts only when homed and load/reset cancel it
        r_bc, p1 = _frame_of(homing, self._change)
        measured_c = r_bc.T @ (mean.position - p1)
        if target.point is not None:  # the stored point, carried through the correction
            stored_b = np.array(_taught_window(homing, target.point).position.as_tuple())
            if self._change is not None:
                stored_b = carry_point(stored_b, self._change)
            expected_c = r_bc.T @ (stored_b - p1)
        else:
            assert target.expected_c is not None
            expected_c = np.array(target.expected_c)
        deviation_c_mm = (measured_c - expected_c) * 1000.0
        deviation_mm = float(np.linalg.norm(deviation_c_mm))
        tolerance = self.params.verify_tolerance_mm
        within = deviation_mm <= tolerance
        verdict = f"{'within' if within else 'outside'} the {tolerance:g} mm tolerance"
        if target.point is not None:
            message = f"P{target.point} is {deviation_mm:.2f} mm from where it was taught"
        else:
            message = f"the tracker is {deviation_mm:.2f} mm from the expected point"
        return VerifyResult(
            ok=True,
            command="verify",
            message=f"{message} ({verdict})",
            point=target.point,
            expected_c=Vector3.of(expected_c),
            measured_c=Vector3.of(measured_c),
            deviation_mm=deviation_mm,
            deviation_c_mm=Vector3.of(deviation_c_mm),
            tolerance_mm=tolerance,
            within_tolerance=within,
            **_window_fields(mean.window),
            **self._flags(),
        )

    def _resolve(self, proposal: Proposal) -> None:
        if proposal is not self._proposal:
            raise RuntimeError("not the pending proposal")
        self._proposal = None

    def _set_state(self, state: CalibrationState) -> None:
        if state.homing is not self._state.homing:
            self._change = None  # a correction belongs to the homing it was measured for
        self._state = state
        self._transform = _transform_for(state, self._change)
        tool = state.tool
        self._tip = None if tool is None else tool.tip_offset_m.as_tuple()

    def _flags(self) -> _Flags:
        return {
            "home_done": self.home_done,
            "zero_done": self.zero_done,
            "teach_point_order": self.teach_point_order,
        }


def _taught_window(homing: AnyHoming, point: int) -> Window:
    """Taught point ``point`` (from 1): P1-P3, or a fitted frame's recorded point."""
    if isinstance(homing, FittedHoming):
        return homing.points[point - 1].window
    return (homing.p1, homing.p2, homing.p3)[point - 1]


def _spread(window: Window) -> _Spread:
    return {
        "spread_mm": window.spread_mm,
        "spread_deg": window.spread_deg,
        "rms_mm": window.rms_mm,
        "rms_deg": window.rms_deg,
    }


def _window_fields(window: Window) -> _WindowFields:
    return {"samples": window.samples, **_spread(window)}


def _within_reach(point_c: Vec3) -> bool:
    """Whether a point given in F_c [m] (a verify's expected one, a fit's known one) is finite
    and within ±MAX_ABS_ZERO_OFFSET_M, as every homed point is."""
    return all(math.isfinite(v) and abs(v) <= MAX_ABS_ZERO_OFFSET_M for v in point_c)
