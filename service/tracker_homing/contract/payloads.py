"""Pydantic models of the JSON payloads on the wire (contract §5).

They are the contract and the source of the JSON Schemas in ``schemas/`` (see
:mod:`tracker_homing.contract.json_schemas`). The hot path does not validate through them: raw
samples are read by :mod:`tracker_homing.wire.raw_json`, and poses
(:mod:`tracker_homing.wire.pose_json`), status documents and replies are serialised directly;
tests validate real payloads against these models and their schemas.

Models of what the service *sends* (homed pose, status, replies) are closed
(``extra="forbid"``, i.e. ``additionalProperties: false``) so that a field added to
the service without its model is caught by the tests. The raw sample, which others
send, is open: unknown fields are ignored. The readers of what the service sends (client,
CLI, console) validate with these same models but ignore unknown fields
(:mod:`tracker_homing.contract.reading`), so an older reader accepts a newer service.

Command replies are discriminated unions: on ``command`` (teach, zero, reset, load)
and, for ``teach``, on ``point`` (1 or 2: a point stored; 3: homing done, with the
frame quality).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    WithJsonSchema,
    model_validator,
)

from .keys import TRACKER_ID_PATTERN
from .params import HomingParams

_MATRIX3_SCHEMA: dict[str, Any] = {
    "type": "array",
    "minItems": 3,
    "maxItems": 3,
    "items": {"type": "array", "minItems": 3, "maxItems": 3, "items": {"type": "number"}},
}
Row3 = Annotated[list[float], Field(min_length=3, max_length=3)]
RotationMatrix = Annotated[list[Row3], Field(min_length=3, max_length=3)]
"""A 3x3 matrix, row-major: ``[[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]]`` (validated)."""
Matrix3 = Annotated[list[list[float]], WithJsonSchema(_MATRIX3_SCHEMA)]
"""A 3x3 matrix, row-major, as in the calibration file: its schema says 3x3, while validation
leaves the shape to the loader (which reports a wrong one in its own words)."""

TrackerId = Annotated[
    str,
    Field(
        pattern=f"^{TRACKER_ID_PATTERN}$",
        description="tracker id: 1 to 64 of A-Z a-z 0-9 _ -",
    ),
]
TeachPointOrder = Annotated[
    int, Field(ge=0, le=3, description="0 none, 1 P1 stored, 2 P2 stored, 3 P3 stored (homed)")
]
ErrorCode = Literal[
    "busy",
    "not_homed",
    "frame_drift",
    "duplicate_feed",
    "reference_moved",
    "reference_lost",
    "too_close",
    "collinear",
    "too_few_points",
    "too_many_points",
    "no_revision",
    "moved",
    "too_little_rotation",
    "pivot_residual",
    "timeout",
    "cancelled",
    "shutting_down",
    "no_file",
    "invalid_file",
    "save_failed",
    "unknown_tracker",
    "bad_request",
    "internal",
]
"""Every error code a reply or ``status.last_error`` can carry."""

_CLOSED = ConfigDict(extra="forbid", allow_inf_nan=False)


class Vector3(BaseModel):
    """A position [m] (or a deviation, where the field says so)."""

    model_config = ConfigDict(extra="forbid")

    x: float
    y: float
    z: float

    @classmethod
    def of(cls, v: Iterable[float]) -> Vector3:
        """From ``(x, y, z)`` (a tuple or a numpy array)."""
        x, y, z = (float(c) for c in v)
        return cls(x=x, y=y, z=z)

    def as_tuple(self) -> tuple[float, float, float]:
        """``(x, y, z)``."""
        return (self.x, self.y, self.z)


class Quaternion(BaseModel):
    """A unit quaternion, Hamilton convention (ROS field order x, y, z, w).

    The core computes with ``(w, x, y, z)`` tuples; :meth:`of_wxyz` and :meth:`wxyz` are the
    one place where the two orders meet.
    """

    model_config = ConfigDict(extra="forbid")

    x: float
    y: float
    z: float
    w: float

    @classmethod
    def of_wxyz(cls, q: Sequence[float]) -> Quaternion:
        """From a ``(w, x, y, z)`` tuple."""
        return cls(w=float(q[0]), x=float(q[1]), y=float(q[2]), z=float(q[3]))

    def wxyz(self) -> tuple[float, float, float, float]:
        """``(w, x, y, z)``."""
        return (self.w, self.x, self.y, self.z)


def vector_json(v: Sequence[float]) -> dict[str, float]:
    """``{"x", "y", "z"}`` of an ``(x, y, z)`` tuple, for the per-sample paths (no model)."""
    return {"x": v[0], "y": v[1], "z": v[2]}


def quaternion_json(q: Sequence[float]) -> dict[str, float]:
    """``{"x", "y", "z", "w"}`` (the wire's order) of a ``(w, x, y, z)`` tuple, for the
    per-sample paths; :class:`Quaternion` does the same for everything else."""
    return {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}


# --- raw sample (in) ----------------------------------------------------------------------


def _raw_sample_schema(schema: dict[str, Any]) -> None:
    """Exactly one of ``orientation``/``rotmat``; neither may be null (the model allows None
    only to mean "absent")."""
    properties = schema["properties"]
    for name in ("orientation", "rotmat"):
        prop = properties[name]
        (value,) = [s for s in prop.pop("anyOf") if s.get("type") != "null"]
        prop.pop("default", None)
        prop.update(value)
    schema["oneOf"] = [{"required": ["orientation"]}, {"required": ["rotmat"]}]


class RawSample(BaseModel):
    """A raw tracker pose in the base-station frame F_b.

    Exactly one of ``orientation`` and ``rotmat`` gives R_b,tr. Every number is finite
    (JSON has no NaN or Infinity; a sample carrying them is dropped). Unknown fields
    are ignored.
    """

    model_config = ConfigDict(
        extra="allow", allow_inf_nan=False, json_schema_extra=_raw_sample_schema
    )

    position: Vector3 = Field(description="tracker origin p_b in F_b [m]")
    orientation: Quaternion | None = Field(
        None, description="R_b,tr as a unit quaternion (|q| within 1e-3 of 1)"
    )
    rotmat: RotationMatrix | None = Field(
        None, description="R_b,tr as a 3x3 row-major matrix (a rotation within 1e-3)"
    )
    stamp: float | None = Field(None, description="seconds (any epoch); receive time if absent")
    seq: int | None = Field(None, ge=0, lt=2**63, description="sequence number")

    @model_validator(mode="after")
    def _one_finite_orientation(self) -> RawSample:
        if (self.orientation is None) == (self.rotmat is None):
            raise ValueError("give exactly one of orientation and rotmat")
        numbers = [*self.position.model_dump().values()]
        if self.orientation is not None:
            numbers += self.orientation.model_dump().values()
        for row in self.rotmat or []:
            numbers += row
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError("every number must be finite")
        return self


# --- homed pose (out) ---------------------------------------------------------------------


class HomedPose(BaseModel):
    """One output pose per accepted raw sample, in F_c (``frame='homed'``) or F_b (``'raw'``)."""

    model_config = _CLOSED

    tracker: TrackerId
    seq: int = Field(ge=0, description="the raw sample's seq, or a counter where it had none")
    stamp: float = Field(description="the raw sample's stamp [s], or its receive time")
    frame: Literal["raw", "homed"]
    position: Vector3 = Field(description="[m]")
    orientation: Quaternion = Field(description="unit, w >= 0")
    rotmat: RotationMatrix = Field(description="the orientation as a row-major rotation matrix")
    zyx_deg: list[float] = Field(
        min_length=3, max_length=3, description="[gamma, beta, alpha] deg, R = Rz Ry Rx"
    )
    home_done: bool
    zero_done: bool
    teach_point_order: TeachPointOrder
    waiting_for_avg: bool
    frame_valid: bool = Field(
        description="false while a reference tracker says F_b moved (watch) or is lost "
        "(compensate); true without a reference tracker"
    )


# --- command replies ----------------------------------------------------------------------


class FrameQuality(BaseModel):
    """|P1P2|, |P1P3| [m] and the angle between P1→P2 and P1→P3 [deg]."""

    model_config = _CLOSED

    p1_p2_m: float = Field(ge=0.0)
    p1_p3_m: float = Field(ge=0.0)
    angle_deg: float = Field(ge=0.0, le=180.0)


class FrameUncertainty(BaseModel):
    """1σ of a taught frame, propagated linearly from the windows' covariances (§3).

    The noise of a later sample is not included: this is how well the frame itself is known.
    """

    model_config = _CLOSED

    origin_mm: float = Field(ge=0.0, description="RMS radius of the origin's error [mm]")
    origin_c_mm: Vector3 = Field(description="1σ of the origin along F_c's x, y, z [mm]")
    x_axis_deg: float = Field(ge=0.0, description="RMS tilt of the X axis [deg]")
    y_axis_deg: float = Field(ge=0.0, description="RMS tilt of the Y axis [deg]")
    z_axis_deg: float = Field(ge=0.0, description="RMS tilt of the Z axis [deg]")
    point_1m_mm: float = Field(
        ge=0.0, description="RMS error of a homed point 1 m from P1, over all directions [mm]"
    )
    point_1m_worst_mm: float = Field(ge=0.0, description="the same in the worst direction [mm]")


class _Ok(BaseModel):
    model_config = _CLOSED

    ok: Literal[True]
    message: str = Field(description="what was done, a sentence for a person")


class _Flags(BaseModel):
    """The flags after the command."""

    model_config = _CLOSED

    home_done: bool
    zero_done: bool
    teach_point_order: TeachPointOrder


class _Window(BaseModel):
    """The averaged window: samples used and their spread (the peak is the ``moved`` rule)."""

    model_config = _CLOSED

    samples: int = Field(ge=1, description="samples averaged")
    spread_mm: float = Field(ge=0.0, description="largest distance of a position to the mean")
    spread_deg: float = Field(ge=0.0, description="largest angle of an orientation to the mean")
    rms_mm: float = Field(ge=0.0, description="RMS distance of the positions to their mean")
    rms_deg: float = Field(ge=0.0, description="RMS angle of the orientations to their mean")


class _TeachWindow(_Window):
    position_b: Vector3 = Field(description="the averaged position in F_b [m]")
    orientation_b: Quaternion = Field(description="the averaged orientation in F_b")


class TeachPointResult(_Ok, _TeachWindow, _Flags):
    """``teach`` stored P1 or P2; teach the next point."""

    command: Literal["teach"]
    point: Literal[1, 2]


class TeachHomedResult(_Ok, _TeachWindow, _Flags):
    """``teach`` stored P3: homing done (and saved), with the frame quality."""

    command: Literal["teach"]
    point: Literal[3]
    quality: FrameQuality
    uncertainty: FrameUncertainty | None = Field(
        description="how well the frame is known; null when a window had a single sample"
    )


class ZeroResult(_Ok, _Window, _Flags):
    """``zero`` done (and saved): the offset (p0, R0) taken on the homed or the raw pose."""

    command: Literal["zero"]
    p0: Vector3 = Field(description="position offset p0 [m]")
    r0: Quaternion = Field(description="orientation offset R0")


class ResetResult(_Ok, _Flags):
    """``reset`` cleared homing and zeroing in memory (the file is unchanged)."""

    command: Literal["reset"]


class LoadResult(_Ok, _Flags):
    """``load`` replaced homing and zeroing with the file's."""

    command: Literal["load"]


class CancelResult(_Ok, _Flags):
    """``cancel`` ended the averaging in progress, or found none (a no-op)."""

    command: Literal["cancel"]
    cancelled: str | None = Field(
        description="what was cancelled ('teach P2', 'zero', 'verify P1'), null when nothing was"
    )


class VerifyResult(_Ok, _Window, _Flags):
    """``verify`` averaged a window at a taught (or a given) point and compared it.

    Deviations are measured − stored (or − expected), in mm; ``deviation_c_mm`` is along the
    F_c axes. It never changes homing, zero or the file.
    """

    command: Literal["verify"]
    point: Literal[1, 2, 3] | None = Field(description="the taught point compared; null: expected")
    expected_c: Vector3 = Field(description="where the tracker should be, in F_c [m]")
    measured_c: Vector3 = Field(description="where the window's mean is, in F_c [m]")
    deviation_mm: float = Field(ge=0.0, description="|measured − expected| [mm]")
    deviation_c_mm: Vector3 = Field(description="measured − expected along the F_c axes [mm]")
    tolerance_mm: float = Field(gt=0.0, description="verify_tolerance_mm in force")
    within_tolerance: bool


class ToolOffset(BaseModel):
    """The tool tip found by a pivot calibration (contract §10): every position the service
    reports, teaches, zeroes or verifies is the tip's, ``p_tip_b = p_b + R_b,tr t_tr``."""

    model_config = _CLOSED

    tip_offset_m: Vector3 = Field(description="t_tr: the tip in the tracker frame F_tr [m]")
    pivot_b: Vector3 = Field(description="the divot the tip rested in, in F_b [m]")
    rms_mm: float = Field(ge=0.0, description="RMS of |R_i t_tr + p_i − p_pivot| [mm]")
    rotation_range_deg: float = Field(
        ge=0.0, le=180.0, description="largest angle between two orientations of the window"
    )
    samples: int = Field(ge=1, description="samples of the pivot window")


class PivotResult(_Ok, ToolOffset):
    """``pivot`` found the tool tip (and saved it): from now on every position is the tip's."""

    command: Literal["pivot"]


class ToolResult(_Ok):
    """``tool``: the tool tip in force (null: none, positions are the tracker origin's), or
    that it was cleared."""

    command: Literal["tool"]
    tool: ToolOffset | None = Field(description="the tool in force after the command")
    cleared: bool = Field(description="true when this command removed the tool")


class FitQuality(BaseModel):
    """How well a frame fitted to N points fits them (contract §10); points numbered from 1."""

    model_config = _CLOSED

    residuals_mm: list[float] = Field(
        description="|R_bc at_c + origin − measured| of each point, in the order taught [mm]"
    )
    rms_mm: float = Field(ge=0.0, description="RMS of the residuals [mm]")
    worst_point: int = Field(ge=1, description="the point with the largest residual")
    outliers: list[int] = Field(description="the points whose residual is over outlier_mm")
    outlier_mm: float = Field(gt=0.0, description="fit_outlier_mm the points were judged by")


class TeachAtResult(_Ok, _TeachWindow, _Flags):
    """``teach?at=X,Y,Z`` recorded a point whose position in F_c is known, for ``fit``."""

    command: Literal["teach"]
    fit_point: int = Field(ge=1, description="its number among the recorded points")
    at_c: Vector3 = Field(description="its known position in F_c [m]")
    fit_points: int = Field(ge=1, description="how many points are recorded now")


class FitResult(_Ok, FitQuality, _Flags):
    """``fit`` fitted the frame to the recorded points (and saved it)."""

    command: Literal["fit"]
    points: int = Field(ge=3, description="how many points the frame was fitted to")
    dropped: int | None = Field(description="the point left out (fit?drop=N); null: none")
    uncertainty: FrameUncertainty | None = Field(
        description="how well the frame is known; null when a window had a single sample"
    )


class HistoryItem(BaseModel):
    """One saved calibration in ``cmd/history``, with the change of frame since the one before."""

    model_config = _CLOSED

    revision: int = Field(ge=1, description="1, 2, 3, … with every save, never reused")
    saved_at: float = Field(description="when it was saved (UNIX time) [s]")
    kind: str = Field(description="the command whose save made it: teach, fit, zero, load, …")
    method: Literal["three_point", "fitted"] | None = Field(
        description="how its frame was taught; null: no homing"
    )
    home_done: bool
    zero_done: bool
    quality: FrameQuality | FitQuality | None
    uncertainty: FrameUncertainty | None
    tool: dict[str, Any] | None = Field(description="the tool tip saved with it; null: none")
    change_mm: float | None = Field(
        description="how far its origin is from the one before's [mm]; null: either has no frame"
    )
    change_deg: float | None = Field(
        description="the angle between its R_bc and the one before's [deg]; null: either has "
        "no frame"
    )


class HistoryResult(_Ok):
    """``cmd/history``: the saved calibrations, oldest first (read-only)."""

    command: Literal["history"]
    entries: list[HistoryItem]


class LoadRevisionResult(_Ok, _Flags):
    """``load?revision=N`` restored revision N and saved it as a new revision."""

    command: Literal["load"]
    revision: int = Field(ge=1, description="the revision restored")


ExportFormat = Literal["matrix", "xyz-quat", "kuka", "abb", "fanuc", "urdf", "tf2", "json"]
"""The conventions ``cmd/export`` writes the taught frame in (contract §10)."""


class ExportResult(_Ok):
    """The taught frame as text for another system (read-only: changes nothing)."""

    command: Literal["export"]
    format: ExportFormat
    inverse: bool = Field(description="false: F_c in F_b (parent F_b); true: F_b in F_c")
    parent: str = Field(description="the frame the exported pose is expressed in")
    child: str = Field(description="the frame whose pose is exported")
    text: str = Field(description="the frame in the format's own notation, to paste as is")


class CommandFailure(BaseModel):
    """A command that failed (without the ``tracker`` field, as recorded in ``status``)."""

    model_config = _CLOSED

    ok: Literal[False]
    command: str = Field(
        description="the command (teach, zero, reset, load, cancel, verify), or what was asked "
        "when the key "
        "itself was refused (an unknown command's name, 'cmd/teach', 'status', ...)"
    )
    error: ErrorCode
    message: str = Field(description="what went wrong, a sentence for a person")


class _Replied(BaseModel):
    tracker: TrackerId


class TeachPointReply(TeachPointResult, _Replied):
    """Ok reply: P1 or P2 stored."""


class TeachHomedReply(TeachHomedResult, _Replied):
    """Ok reply: P3 stored, homing done."""


class ZeroReply(ZeroResult, _Replied):
    """Ok reply: zeroed."""


class ResetReply(ResetResult, _Replied):
    """Ok reply: reset."""


class LoadReply(LoadResult, _Replied):
    """Ok reply: calibration loaded."""


class CancelReply(CancelResult, _Replied):
    """Ok reply: cancelled (or nothing to cancel)."""


class VerifyReply(VerifyResult, _Replied):
    """Ok reply: a point verified."""


class ExportReply(ExportResult, _Replied):
    """Ok reply: the taught frame exported."""


class PivotReply(PivotResult, _Replied):
    """Ok reply: the tool tip found by a pivot calibration."""


class ToolReply(ToolResult, _Replied):
    """Ok reply: the tool tip in force, or cleared."""


class TeachAtReply(TeachAtResult, _Replied):
    """Ok reply: a point of known position recorded."""


class FitReply(FitResult, _Replied):
    """Ok reply: the frame fitted to the recorded points."""


class HistoryReply(HistoryResult, _Replied):
    """Ok reply: the calibration history."""


class LoadRevisionReply(LoadRevisionResult, _Replied):
    """Ok reply: a revision of the history restored."""


class CommandError(CommandFailure):
    """An error reply (``reply_err``) to a command, status or calibration query."""

    tracker: TrackerId | None = Field(
        description="the tracker asked for; null when the id in the key was invalid or the "
        "query failed before it was routed"
    )


class CommandEvent(BaseModel):
    """What the service publishes on ``{prefix}/{id}/commands`` when a command has finished:
    the request as it came, its reply, and where in the raw stream it arrived.

    Commands are queries (or puts) that only the service sees with their replies, so the
    service itself tells a recorder about each one; ``after_seq`` lets a replay issue the
    command between the same two raw samples as the original did.
    """

    model_config = ConfigDict(extra="forbid")

    tracker: TrackerId
    command: str = Field(description="teach, zero, reset, load, cancel or verify")
    via: Literal["query", "put", "ros2"] = Field(
        description="a Zenoh get, a Zenoh put (no reply was sent) or a ROS 2 Trigger call"
    )
    parameters: str = Field(description="the selector parameters as sent, e.g. samples=20")
    payload: str | None = Field(description="the request's payload as text; null: none")
    received: float = Field(description="when the service received it (UNIX time) [s]")
    replied: float = Field(description="when its result was final (UNIX time) [s]")
    after_seq: int | None = Field(
        description="seq of the last raw sample the tracker accepted before the command; null: "
        "none yet"
    )
    ok: bool
    reply: dict[str, Any] = Field(
        description="the reply document (ok reply or error reply), as a get would receive it"
    )


class _At(BaseModel):
    at: datetime = Field(description="when the command finished (UTC)")


class RecordedTeachPoint(TeachPointResult, _At):
    """``status.last_result`` after P1/P2."""


class RecordedTeachHomed(TeachHomedResult, _At):
    """``status.last_result`` after P3."""


class RecordedZero(ZeroResult, _At):
    """``status.last_result`` after a zero."""


class RecordedReset(ResetResult, _At):
    """``status.last_result`` after a reset."""


class RecordedLoad(LoadResult, _At):
    """``status.last_result`` after a load."""


class RecordedCancel(CancelResult, _At):
    """``status.last_result`` after a cancel."""


class RecordedTeachAt(TeachAtResult, _At):
    """``status.last_result`` after a point of known position."""


class RecordedFit(FitResult, _At):
    """``status.last_result`` after a fit."""


class RecordedLoadRevision(LoadRevisionResult, _At):
    """``status.last_result`` after a revision was restored."""


class RecordedVerify(VerifyResult, _At):
    """``status.verify``: the last verify that completed."""


class RecordedPivot(PivotResult, _At):
    """``status.last_result`` after a pivot calibration."""


class RecordedTool(ToolResult, _At):
    """``status.last_result`` after the tool was cleared."""


class RecordedFailure(CommandFailure, _At):
    """``status.last_error``: the last command that failed."""


def _result_tag(value: Any) -> str | None:
    """The union member of a reply or recorded result: the command, and for teach the point."""
    if isinstance(value, dict):
        command, point = value.get("command"), value.get("point")
    else:
        command, point = getattr(value, "command", None), getattr(value, "point", None)
    if command == "teach":
        at = value.get("at_c") if isinstance(value, dict) else getattr(value, "at_c", None)
        if at is not None:
            return "teach-at"
        return "teach-homed" if point == 3 else "teach-point"
    if command == "load":
        restored = (
            value.get("revision") if isinstance(value, dict) else getattr(value, "revision", None)
        )
        return "load" if restored is None else "load-revision"
    return command if isinstance(command, str) else None


CommandReply = Annotated[
    Annotated[TeachPointReply, Tag("teach-point")]
    | Annotated[TeachHomedReply, Tag("teach-homed")]
    | Annotated[ZeroReply, Tag("zero")]
    | Annotated[ResetReply, Tag("reset")]
    | Annotated[LoadReply, Tag("load")]
    | Annotated[CancelReply, Tag("cancel")]
    | Annotated[VerifyReply, Tag("verify")]
    | Annotated[ExportReply, Tag("export")]
    | Annotated[PivotReply, Tag("pivot")]
    | Annotated[ToolReply, Tag("tool")]
    | Annotated[TeachAtReply, Tag("teach-at")]
    | Annotated[FitReply, Tag("fit")]
    | Annotated[HistoryReply, Tag("history")]
    | Annotated[LoadRevisionReply, Tag("load-revision")],
    Discriminator(_result_tag),
]
"""The ok reply to ``get`` on ``cmd/<name>``: one of fourteen shapes (exactly one matches)."""

TeachReply = Annotated[
    Annotated[TeachPointReply, Tag("teach-point")]
    | Annotated[TeachHomedReply, Tag("teach-homed")]
    | Annotated[TeachAtReply, Tag("teach-at")],
    Discriminator(_result_tag),
]
"""The ok reply to ``cmd/teach``: a point stored (1, 2), homing done (3), or a point of known
position recorded (``teach?at=``)."""

RecordedResult = Annotated[
    Annotated[RecordedTeachPoint, Tag("teach-point")]
    | Annotated[RecordedTeachHomed, Tag("teach-homed")]
    | Annotated[RecordedZero, Tag("zero")]
    | Annotated[RecordedReset, Tag("reset")]
    | Annotated[RecordedLoad, Tag("load")]
    | Annotated[RecordedCancel, Tag("cancel")]
    | Annotated[RecordedPivot, Tag("pivot")]
    | Annotated[RecordedTool, Tag("tool")]
    | Annotated[RecordedTeachAt, Tag("teach-at")]
    | Annotated[RecordedFit, Tag("fit")]
    | Annotated[RecordedLoadRevision, Tag("load-revision")],
    Discriminator(_result_tag),
]
"""``status.last_result``: an ok reply without ``tracker``, with ``at`` (verify: ``verify``)."""

CommandResult = (
    TeachPointResult
    | TeachHomedResult
    | ZeroResult
    | ResetResult
    | LoadResult
    | CancelResult
    | VerifyResult
    | ExportResult
    | PivotResult
    | ToolResult
    | TeachAtResult
    | FitResult
    | HistoryResult
    | LoadRevisionResult
    | CommandFailure
)
"""What a command produces: one ok result or a failure (the reply without ``tracker``)."""


# --- status (out) -------------------------------------------------------------------------


class PendingCommand(BaseModel):
    """The teach or zero now averaging."""

    model_config = _CLOSED

    command: Literal["teach", "zero", "verify", "pivot"]
    point: int | None = Field(
        ge=1, le=3, description="the point a teach or verify averages; null for zero (or expected)"
    )
    collected: int = Field(ge=0, description="samples collected so far")
    target: int = Field(ge=1, description="samples to average")
    source: Literal["query", "put"] = Field(description="a get waits for the reply, or a put")


class SampleCounters(BaseModel):
    """Raw samples accepted and rejected since the service started."""

    model_config = _CLOSED

    accepted: int = Field(ge=0)
    rejected: int = Field(ge=0)
    rejected_by_reason: dict[str, Annotated[int, Field(ge=0)]] = Field(
        description="reason (not_json, non_finite, bad_quaternion_norm, not_rotation, ...) -> count"
    )
    out_of_order: int = Field(
        0,
        ge=0,
        description="accepted samples whose seq was not above the previous one's, whose stamp "
        "was below it, or that came from another source (a feeder restart counts one)",
    )
    duplicate_feeds: int = Field(
        0, ge=0, description="times a second feed of this tracker was detected"
    )


class MavlinkOutStats(BaseModel):
    """The MAVLink output of the homed pose (only for the tracker it sends)."""

    model_config = _CLOSED

    sent: int = Field(ge=0, description="VISION_POSITION_ESTIMATE messages sent")
    dropped: int = Field(ge=0, description="poses skipped by the rate limit (stamp or wall time)")
    out_of_order: int = Field(ge=0, description="poses not newer than the last one sent")
    clock_resets: int = Field(ge=0, description="times the sender's stamps restarted > 1 s back")
    heartbeats: int = Field(ge=0, description="HEARTBEAT messages sent (1 Hz)")
    errors: int = Field(ge=0, description="send errors")
    reset_counter: int = Field(ge=0, description="the message's reset_counter (bumped on a jump)")
    max_rate_hz: float = Field(gt=0.0, description="[Hz]")
    frame: Literal["enu-to-ned", "none"]


class ReferenceCorrection(BaseModel):
    """The rigid change of F_b applied to the homing in compensate mode."""

    model_config = _CLOSED

    translation_mm: Vector3 = Field(description="t_T, in F_b [mm]")
    rotation_deg: float = Field(ge=0.0, description="the angle of R_T [deg]")


class ReferenceStatus(BaseModel):
    """The reference tracker's view of F_b (contract §9)."""

    model_config = _CLOSED

    tracker: TrackerId
    mode: Literal["watch", "compensate"]
    state: Literal["not_recorded", "ok", "drifted", "lost"] = Field(
        description="not_recorded: the homing holds no reference pose; drifted: beyond "
        "reference_drift_mm or reference_drift_deg; lost: no sample for loss_timeout_s"
    )
    drift_mm: float | None = Field(description="REF's mean position now vs at homing [mm]")
    drift_deg: float | None = Field(description="REF's orientation now vs at homing [deg]")
    correction: ReferenceCorrection | None = Field(description="in force (compensate mode)")


class ServiceInfo(BaseModel):
    """Which service process serves the tracker (to name it when two would serve one id)."""

    model_config = _CLOSED

    zid: str = Field(description="the service's Zenoh session id")
    host: str = Field(description="the host name it runs on")
    pid: int = Field(ge=1, description="its process id")
    started_at: datetime = Field(description="when it started (UTC)")


class PutCounters(BaseModel):
    """Samples on ``cmd/*`` (no reply): executed puts, ignored falling edges, refused payloads,
    and samples of another kind than put, which are never commands."""

    model_config = _CLOSED

    executed: int = Field(ge=0, description="puts with an empty payload, JSON true or 1")
    falling_edge: int = Field(ge=0, description="puts with JSON false, 0 or null: ignored")
    invalid: int = Field(ge=0, description="puts with any other payload: not executed")
    not_put: int = Field(
        ge=0, description="samples of another kind than put (a DELETE): not commands, ignored"
    )


STATUS_OPTIONAL_FIELDS = ("mavlink_unrouted", "mavlink_out")
"""The status fields present only where the service has that MAVLink input or output."""


def _status_schema(schema: dict[str, Any]) -> None:
    """The MAVLink fields are present only when the service has that MAVLink input/output."""
    schema["required"] = [name for name in schema["required"] if name not in STATUS_OPTIONAL_FIELDS]
    for name in STATUS_OPTIONAL_FIELDS:
        prop = schema["properties"][name]
        (value,) = [s for s in prop.pop("anyOf") if s.get("type") != "null"]
        prop.pop("default", None)
        prop.update(value)


class Status(BaseModel):
    """The status of one tracker: flags, pending command, tracking, counters, last results."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra=_status_schema)

    tracker: TrackerId
    status_seq: int = Field(
        ge=1,
        description="numbers the status documents of this tracker that this service process "
        "built, publications and query replies alike: of two, the higher is the newer",
    )
    frame: Literal["raw", "homed"] = Field(description="the frame of the homed poses")
    home_done: bool
    zero_done: bool
    teach_point_order: TeachPointOrder
    waiting_for_avg: bool
    pending: PendingCommand | None
    tracking: Literal["ok", "lost", "never"] = Field(
        description="ok: samples arrive; lost: none for loss_timeout_s; never: none yet"
    )
    last_sample_age_s: float | None = Field(ge=0.0, description="[s]; null before any sample")
    loss_timeout_s: float = Field(gt=0.0, description="[s]")
    lost_count: int = Field(ge=0, description="times tracking was lost since the start")
    last_lost_at: datetime | None = Field(description="when tracking was last lost (UTC)")
    last_gap_s: float | None = Field(
        ge=0.0, description="[s] without samples before tracking was last regained"
    )
    samples: SampleCounters
    duplicate_feed: bool = Field(
        False,
        description="two feeds publish this tracker's raw samples now (out-of-order samples "
        "within 5 s of each other)",
    )
    puts: PutCounters
    last_error: RecordedFailure | None
    last_result: RecordedResult | None
    verify: RecordedVerify | None = Field(description="the last verify that completed")
    uncertainty: FrameUncertainty | None = Field(description="of the homing in force")
    frame_valid: bool = Field(description="as in the homed poses")
    reference: ReferenceStatus | None = Field(
        description="only with a reference tracker (serve --reference-tracker)"
    )
    parameters: HomingParams = Field(description="the parameters in force")
    taught_parameters: HomingParams | None = Field(
        description="the parameters the homing in force was taught under (its file's), when "
        "they differ from `parameters`: its points keep them; null when equal or not homed"
    )
    calibration_path: str = Field(description="the calibration file, absolute")
    service: ServiceInfo
    version: str = Field(description="the service's package version")
    kernel: Literal["native", "python"] = Field(
        description="what computes the per-sample path (parse, checks, transform, homed JSON): "
        "the native extension tracker_homing_native, or the pure-Python reference"
    )
    mavlink_unrouted: dict[str, Annotated[int, Field(ge=0)]] | None = Field(
        None,
        description="only with a MAVLink input: messages not routed to a tracker, by reason",
    )
    mavlink_out: MavlinkOutStats | None = Field(
        None, description="only on the tracker whose homed pose goes out over MAVLink"
    )
