"""The console's words: a status payload read defensively, and sentences for a person.

Everything here is pure (no I/O, no clock): the page passes in what it measured.
Payloads come from the network, so every field is checked and a bad one reads as absent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..contract.keys import is_tracker_id
from ..core.rotations import matrix_to_zyx_deg
from .poses import Pose

DEFAULT_AVG_TIMEOUT_S = 10.0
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


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def _count(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _dict(value: Any) -> dict[str, Any] | None:
    return value if isinstance(value, dict) else None


@dataclass(frozen=True)
class Pending:
    """The averaging in progress: teach (point 1..3), zero or verify (point 1..3)."""

    command: str
    point: int | None
    collected: int
    target: int


@dataclass(frozen=True)
class Reference:
    """``status.reference``: the reference tracker and how far it moved since homing."""

    tracker: str
    state: str
    drift_mm: float | None
    drift_deg: float | None


@dataclass(frozen=True)
class StatusView:
    """What the console uses of a status payload (SPEC 5)."""

    tracker: str
    home_done: bool
    zero_done: bool
    teach_point_order: int
    pending: Pending | None
    tracking: str
    last_sample_age_s: float | None
    avg_timeout_s: float
    parameters: dict[str, Any]
    last_result: dict[str, Any] | None
    last_error: dict[str, Any] | None
    reference: Reference | None
    accepted: int | None  # samples accepted so far: grows while one service process runs

    @property
    def signature(self) -> tuple[Any, ...]:
        """Changes whenever the calibration in force may have changed."""
        at = None if self.last_result is None else self.last_result.get("at")
        return (self.home_done, self.zero_done, self.teach_point_order, at)

    def newest_outcome(self) -> tuple[bool, dict[str, Any]] | None:
        """``last_result`` or ``last_error``, whichever is newer (ISO times of one clock)."""
        result, failure = self.last_result, self.last_error
        if result is None or failure is None:
            if result is not None:
                return True, result
            return None if failure is None else (False, failure)
        newer = str(result.get("at")) >= str(failure.get("at"))
        return (True, result) if newer else (False, failure)


def _newest(*results: dict[str, Any] | None) -> dict[str, Any] | None:
    """The newest of results with an ``at`` (ISO times of one clock); verify results are kept
    apart from the others in the status, the page shows whichever came last."""
    present = [r for r in results if r is not None]
    return max(present, key=lambda r: str(r.get("at")), default=None)


def _pending(doc: Any) -> Pending | None:
    pending = _dict(doc)
    if pending is None or not isinstance(pending.get("command"), str):
        return None
    point = _count(pending.get("point"))
    collected = _count(pending.get("collected")) or 0
    target = _count(pending.get("target"))
    return Pending(
        command=pending["command"],
        point=point if point in (1, 2, 3) else None,
        collected=max(collected, 0),
        target=target if target is not None and target > 0 else max(collected, 1),
    )


def _reference(doc: Any) -> Reference | None:
    reference = _dict(doc)
    if reference is None or not isinstance(reference.get("tracker"), str):
        return None
    if not is_tracker_id(reference["tracker"]):
        return None
    state = reference.get("state")
    return Reference(
        tracker=reference["tracker"],
        state=state if isinstance(state, str) else "unknown",
        drift_mm=_number(reference.get("drift_mm")),
        drift_deg=_number(reference.get("drift_deg")),
    )


def parse_status(doc: Any) -> StatusView | None:
    """A status payload, or None when it is not one (no valid ``tracker``)."""
    status = _dict(doc)
    if status is None:
        return None
    tracker = status.get("tracker")
    if not isinstance(tracker, str) or not is_tracker_id(tracker):
        return None
    order = _count(status.get("teach_point_order"))
    parameters = _dict(status.get("parameters")) or {}
    timeout = _number(parameters.get("avg_timeout_s"))
    tracking = status.get("tracking")
    return StatusView(
        tracker=tracker,
        home_done=status.get("home_done") is True,
        zero_done=status.get("zero_done") is True,
        teach_point_order=order if order in (0, 1, 2, 3) else 0,
        pending=_pending(status.get("pending")),
        tracking=tracking if isinstance(tracking, str) else "unknown",
        last_sample_age_s=_number(status.get("last_sample_age_s")),
        avg_timeout_s=timeout if timeout is not None and timeout > 0 else DEFAULT_AVG_TIMEOUT_S,
        parameters=parameters,
        last_result=_newest(_dict(status.get("last_result")), _dict(status.get("verify"))),
        last_error=_dict(status.get("last_error")),
        reference=_reference(status.get("reference")),
        accepted=_count((_dict(status.get("samples")) or {}).get("accepted")),
    )


def next_teach_point(status: StatusView | None) -> int:
    """The point the next ``teach`` stores: after P3 (homed) a new sequence starts at P1."""
    order = 0 if status is None else status.teach_point_order
    return 1 if order >= 3 else order + 1


def _averaging(pending: Pending) -> str:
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


def state_sentence(tracker: str, status: StatusView | None, alive: bool) -> str:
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


def flags_line(status: StatusView) -> str:
    """teach_point_order and the Home / Zero done flags."""
    order = status.teach_point_order
    stored = " ".join(f"P{n} {'✓' if order >= n else '·'}" for n in (1, 2, 3))
    home = "✓" if status.home_done else "✗"
    zero = "✓" if status.zero_done else "✗"
    return f"teach_point_order {order} ({stored}) · Home done {home} · Zero done {zero}"


def tracking_line(status: StatusView | None, rate_hz: float, silence_s: float | None) -> str:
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


def _mm(value: Any) -> str:
    number = _number(value)
    return "?" if number is None else f"{number * 1000.0:.1f} mm"


def _figure(key: str, value: Any) -> str | None:
    number = _number(value)
    if number is None:
        return None
    for suffix, unit in (("_mm", "mm"), ("_deg", "°"), ("_m", "m")):
        if key.endswith(suffix):
            name = key[: -len(suffix)].replace("_", " ")
            shown = f"{number:.2f}" if unit != "m" else f"{number:.4f}"
            return f"{name} {shown}{'' if unit == '°' else ' '}{unit}"
    return f"{key.replace('_', ' ')} {number:g}"


def _figures(doc: Any) -> str:
    """Every numeric entry of a dict, with units from its key's suffix (_mm, _deg, _m)."""
    if not isinstance(doc, dict):
        return ""
    shown = [_figure(str(k), v) for k, v in doc.items()]
    return ", ".join(s for s in shown if s is not None)


def _window(doc: dict[str, Any]) -> str:
    samples = _count(doc.get("samples"))
    spread_mm, spread_deg = _number(doc.get("spread_mm")), _number(doc.get("spread_deg"))
    if samples is None or spread_mm is None or spread_deg is None:
        return ""
    return f"{samples} samples, spread {spread_mm:.2f} mm / {spread_deg:.3f}°"


def _verify(doc: dict[str, Any]) -> str:
    point = _count(doc.get("point"))
    what = f"Verify P{point}" if point is not None else "Verify"
    deviation = _number(doc.get("deviation_mm"))
    tolerance = _number(doc.get("tolerance_mm"))
    along = _dict(doc.get("deviation_c_mm")) or {}
    parts = [f"{k} {v:+.2f}" for k in "xyz" if (v := _number(along.get(k))) is not None]
    text = f"{what}: deviation {'?' if deviation is None else f'{deviation:.2f}'} mm"
    if parts:
        text += f" ({', '.join(parts)} mm along F_c)"
    within = doc.get("within_tolerance")
    limit = "" if tolerance is None else f" the {tolerance:g} mm tolerance"
    if within is True:
        text += f": within{limit}"
    elif within is False:
        text += f": OUTSIDE{limit}"
    return text


def outcome_tone(ok: bool, doc: dict[str, Any]) -> str:
    """How a result reads: ``ok``, ``warning`` (done, but a verify OUTSIDE its tolerance) or
    ``error`` (refused or failed)."""
    if not ok:
        return "error"
    if doc.get("command") == "verify" and doc.get("within_tolerance") is not True:
        return "warning"
    return "ok"


def describe_outcome(ok: bool, doc: dict[str, Any]) -> str:
    """A command's reply (or ``status.last_result``/``last_error``) as a sentence."""
    command = str(doc["command"]) if isinstance(doc.get("command"), str) else "command"
    message = str(doc["message"]) if isinstance(doc.get("message"), str) else ""
    if not ok:
        code = str(doc["error"]) if isinstance(doc.get("error"), str) else "error"
        verb = "refused" if code in REFUSALS else "failed"
        return f"{command.capitalize()} {verb} ({code}): {message}"
    if command == "verify":
        return _verify(doc)
    details = [_window(doc)]
    quality = _dict(doc.get("quality"))
    if quality is not None:
        angle = _number(quality.get("angle_deg"))
        details.insert(
            0,
            f"|P1P2| {_mm(quality.get('p1_p2_m'))}, |P1P3| {_mm(quality.get('p1_p3_m'))}, "
            f"angle {'?' if angle is None else f'{angle:.1f}'}°",
        )
    uncertainty = _figures(doc.get("uncertainty"))
    if uncertainty:
        details.append(f"1σ uncertainty: {uncertainty}")
    shown = "; ".join(d for d in details if d)
    return f"{message} ({shown})" if shown else message


def reference_line(reference: Reference, parameters: dict[str, Any]) -> str:
    """The reference tracker's state and its drift against the limits."""
    limit_mm = _number(parameters.get("reference_drift_mm"))
    limit_deg = _number(parameters.get("reference_drift_deg"))
    drift = (
        "no recorded pose"
        if reference.drift_mm is None or reference.drift_deg is None
        else f"drift {reference.drift_mm:.2f} mm / {reference.drift_deg:.3f}°"
    )
    limits = (
        ""
        if limit_mm is None or limit_deg is None
        else f" (limits {limit_mm:g} mm / {limit_deg:g}°)"
    )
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
