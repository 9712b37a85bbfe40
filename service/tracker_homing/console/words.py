"""The console's words: sentences for a person, from the contract's models of the status and
the replies (read by :mod:`~tracker_homing.contract.reading`, so a field this console needs
that a service does not send fails loudly there, never reads as absent here).

Everything here is pure (no I/O, no clock): the page passes in what it measured.
"""

from __future__ import annotations

from ..contract.params import HomingParams
from ..contract.payloads import (
    CommandFailure,
    CommandReply,
    FrameUncertainty,
    PendingCommand,
    RecordedResult,
    RecordedVerify,
    ReferenceStatus,
    Status,
    TeachHomedResult,
    TeachPointResult,
    VerifyResult,
    ZeroResult,
)
from ..core.rotations import matrix_to_zyx_deg
from .poses import Pose

# error codes that mean "the service would not do it" rather than "it did not happen"
REFUSALS = (
    "busy",
    "too_close",
    "collinear",
    "moved",
    "too_little_rotation",
    "pivot_residual",
    "reference_moved",
    "reference_lost",
    "bad_request",
    "unknown_tracker",
)
POINT_HINTS = {
    1: "P1, the origin of the frame",
    2: "P2, a point on the +X axis",
    3: "P3, any point on the +Y side of the X axis",
}

Result = CommandReply | RecordedResult | RecordedVerify | CommandFailure
"""A command's outcome as the console shows it: an ok reply or a recorded result (verify's
included), or a failure (an error reply or ``status.last_error``)."""


def newest_result(status: Status) -> RecordedResult | RecordedVerify | None:
    """``last_result`` or ``verify``, whichever came last: the status keeps verify results
    apart from the others, the page shows the newest."""
    present = [r for r in (status.last_result, status.verify) if r is not None]
    return max(present, key=lambda r: r.at, default=None)


def newest_outcome(status: Status) -> Result | None:
    """The newest of :func:`newest_result` and ``last_error``."""
    result, failure = newest_result(status), status.last_error
    if result is None or failure is None:
        return result if result is not None else failure
    return result if result.at >= failure.at else failure


def signature(status: Status) -> tuple[object, ...]:
    """Changes whenever the calibration in force may have changed."""
    at = None if status.last_result is None else status.last_result.at
    return (status.home_done, status.zero_done, status.teach_point_order, at)


def next_teach_point(status: Status | None) -> int:
    """The point the next ``teach`` stores: after P3 (homed) a new sequence starts at P1."""
    order = 0 if status is None else status.teach_point_order
    return 1 if order >= 3 else order + 1


def _averaging(pending: PendingCommand) -> str:
    samples = f"{pending.collected} of {pending.target} samples"
    if pending.command == "zero":
        return f"Zeroing: hold the tracker still ({samples})."
    point = "" if pending.point is None else f" P{pending.point}"
    if pending.command == "teach":
        return f"Averaging{point}: hold the tracker still ({samples})."
    if pending.command == "verify":
        return f"Verifying{point}: hold the tracker still at{point} ({samples})."
    if pending.command == "pivot":
        return f"Pivot: keep the tip in the divot and turn the tracker about it ({samples})."
    return f"{pending.command.capitalize()}: averaging ({samples})."


def state_sentence(tracker: str, status: Status | None, alive: bool) -> str:
    """What the operator should do now, in one or two sentences."""
    if not alive:
        return (
            f"No service is serving {tracker} right now (its alive token is gone): "
            "waiting for it to come back."
        )
    if status is None:
        return f"Reading the status of {tracker}…"
    if status.pending is not None:
        return _averaging(status.pending)
    if status.tracking == "never":
        return "No samples from the tracker yet: is it switched on and publishing its raw pose?"
    if status.tracking == "lost":
        return "Tracking lost: bring the tracker back into view of the base stations."
    point = next_teach_point(status)
    teach = f"move the tracker to {POINT_HINTS[point]}, and press Teach P{point}."
    if status.home_done and status.teach_point_order in (1, 2):
        return "Re-teaching (the previous homing stays in force until P3 is stored): " + teach
    if status.home_done:
        return (
            "Homing done: poses are in the taught frame F_c. Verify a point, Zero, "
            "or press Teach P1 to teach the frame again."
        )
    return teach[0].upper() + teach[1:]


def flags_line(status: Status) -> str:
    """teach_point_order and the Home / Zero done flags."""
    order = status.teach_point_order
    stored = " ".join(f"P{n} {'✓' if order >= n else '·'}" for n in (1, 2, 3))
    home = "✓" if status.home_done else "✗"
    zero = "✓" if status.zero_done else "✗"
    return f"teach_point_order {order} ({stored}) · Home done {home} · Zero done {zero}"


def tracking_line(status: Status | None, rate_hz: float, silence_s: float | None) -> str:
    """Tracking ok/lost and the rate of homed poses the console receives."""
    if status is not None and status.tracking == "lost":
        age = status.last_sample_age_s
        since = "" if age is None else f" (no sample for {age:.1f} s)"
        return f"Tracking LOST{since}"
    if status is not None and status.tracking == "never":
        return "Tracking: no sample yet"
    if silence_s is not None:
        return f"No pose received for {silence_s:.1f} s"
    return f"Tracking ok · {rate_hz:.0f} Hz"


def _mm(metres: float) -> str:
    return f"{metres * 1000.0:.1f} mm"


def _uncertainty(uncertainty: FrameUncertainty) -> str:
    """The frame's 1σ figures, with their units."""
    u = uncertainty
    return (
        f"origin {u.origin_mm:.2f} mm, x axis {u.x_axis_deg:.2f}°, y axis {u.y_axis_deg:.2f}°, "
        f"z axis {u.z_axis_deg:.2f}°, point 1m {u.point_1m_mm:.2f} mm, "
        f"point 1m worst {u.point_1m_worst_mm:.2f} mm"
    )


def _window(window: TeachPointResult | TeachHomedResult | ZeroResult) -> str:
    return f"{window.samples} samples, spread {window.spread_mm:.2f} mm / {window.spread_deg:.3f}°"


def _verify(result: VerifyResult) -> str:
    what = f"Verify P{result.point}" if result.point is not None else "Verify"
    along = result.deviation_c_mm
    parts = ", ".join(f"{k} {v:+.2f}" for k, v in zip("xyz", along.as_tuple(), strict=True))
    text = f"{what}: deviation {result.deviation_mm:.2f} mm ({parts} mm along F_c)"
    within = "within" if result.within_tolerance else "OUTSIDE"
    return f"{text}: {within} the {result.tolerance_mm:g} mm tolerance"


def outcome_tone(result: Result) -> str:
    """How a result reads: ``ok``, ``warning`` (done, but a verify OUTSIDE its tolerance) or
    ``error`` (refused or failed)."""
    if isinstance(result, CommandFailure):
        return "error"
    if isinstance(result, VerifyResult) and not result.within_tolerance:
        return "warning"
    return "ok"


def describe_outcome(result: Result) -> str:
    """A command's reply (or ``status.last_result``/``verify``/``last_error``) as a sentence."""
    if isinstance(result, CommandFailure):
        verb = "refused" if result.error in REFUSALS else "failed"
        return f"{result.command.capitalize()} {verb} ({result.error}): {result.message}"
    if isinstance(result, VerifyResult):
        return _verify(result)
    details: list[str] = []
    if isinstance(result, TeachHomedResult):
        quality = result.quality
        details.append(
            f"|P1P2| {_mm(quality.p1_p2_m)}, |P1P3| {_mm(quality.p1_p3_m)}, "
            f"angle {quality.angle_deg:.1f}°"
        )
    if isinstance(result, TeachPointResult | TeachHomedResult | ZeroResult):
        details.append(_window(result))
    if isinstance(result, TeachHomedResult) and result.uncertainty is not None:
        details.append(f"1σ uncertainty: {_uncertainty(result.uncertainty)}")
    return f"{result.message} ({'; '.join(details)})" if details else result.message


def reference_line(reference: ReferenceStatus, parameters: HomingParams) -> str:
    """The reference tracker's state and its drift against the limits."""
    drift = (
        "no recorded pose"
        if reference.drift_mm is None or reference.drift_deg is None
        else f"drift {reference.drift_mm:.2f} mm / {reference.drift_deg:.3f}°"
    )
    limits = f" (limits {parameters.reference_drift_mm:g} mm / {parameters.reference_drift_deg:g}°)"
    return f"Reference {reference.tracker}: {reference.state}, {drift}{limits}"


def pose_numbers(pose: Pose) -> tuple[float, float, float, float, float, float]:
    """x, y, z [mm] and the ZYX angles gamma, beta, alpha [deg] of a pose."""
    r = pose.rotation
    matrix = (
        (float(r[0, 0]), float(r[0, 1]), float(r[0, 2])),
        (float(r[1, 0]), float(r[1, 1]), float(r[1, 2])),
        (float(r[2, 0]), float(r[2, 1]), float(r[2, 2])),
    )
    gamma, beta, alpha = matrix_to_zyx_deg(matrix)
    x, y, z = (float(v) * 1000.0 for v in pose.position)
    return x, y, z, gamma, beta, alpha


def numbers_lines(pose: Pose) -> tuple[str, str]:
    """``x … y … z … mm`` and ``ZYX … °`` (gamma, beta, alpha)."""
    x, y, z, gamma, beta, alpha = pose_numbers(pose)
    return (
        f"x {x:9.2f}  y {y:9.2f}  z {z:9.2f} mm",
        f"ZYX {gamma:8.2f} {beta:7.2f} {alpha:8.2f} °",
    )
