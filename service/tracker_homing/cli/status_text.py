"""`tracker-homing status` on a terminal: a short summary of the status document in words."""

from __future__ import annotations

from typing import Any

_NEXT_STEP = {
    0: "teach P1 next: the tracker at the origin of the cell frame",
    1: "P1 taught; teach P2 next: a point on the +X axis",
    2: "P1 and P2 taught; teach P3 next: any point on the +Y side of the X axis",
    3: "P1, P2 and P3 taught: homed; a teach starts a new sequence at P1",
}


def _yes(flag: object) -> str:
    return "yes" if flag else "no"


def _age(seconds: object) -> str:
    if not isinstance(seconds, int | float):
        return "no sample yet"
    if seconds < 1.0:
        return f"last sample {seconds * 1000:.0f} ms ago"
    return f"last sample {seconds:.1f} s ago"


def _tracking(doc: dict[str, Any]) -> str:
    state = doc.get("tracking", "?")
    parts = [str(state)]
    rate = doc.get("rate_hz")
    if isinstance(rate, int | float):
        parts.append(f"{rate:.0f} Hz")
    parts.append(_age(doc.get("last_sample_age_s")))
    samples = doc.get("samples")
    if isinstance(samples, dict):
        parts.append(
            f"{samples.get('accepted', 0)} samples accepted, {samples.get('rejected', 0)} rejected"
        )
    lost = doc.get("lost_count")
    if isinstance(lost, int) and lost:
        parts.append(f"lost {lost} time(s)")
    if doc.get("duplicate_feed"):
        parts.append("TWO FEEDS on raw (duplicate_feed): stop one")
    return ", ".join(parts)


def _pending(pending: object) -> str:
    if not isinstance(pending, dict):
        return "none"
    command = pending.get("command", "?")
    point = pending.get("point")
    what = f"{command} P{point}" if point else str(command)
    collected, target = pending.get("collected", 0), pending.get("target", 0)
    share = f" ({100 * collected / target:.0f} %)" if isinstance(target, int) and target else ""
    return f"{what}: {collected} of {target} samples{share}"


def _recorded(entry: object) -> str | None:
    if not isinstance(entry, dict):
        return None
    message = entry.get("message") or entry.get("error") or "?"
    at = entry.get("at")
    return f"{message} (at {at})" if at else str(message)


def format_status(doc: dict[str, Any]) -> str:
    """A few lines for a person: frame and flags, teach progress and the next step,
    tracking, the averaging in progress, the last result and the last error."""
    order = doc.get("teach_point_order", 0)
    step = _NEXT_STEP.get(order, f"teach point order {order}")
    if doc.get("home_done") and order != 3:
        step += " (the previous homing stays in force until P3)"
    lines = [
        f"{doc.get('tracker', '?')}: frame {doc.get('frame', '?')}, "
        f"homed {_yes(doc.get('home_done'))}, zeroed {_yes(doc.get('zero_done'))}",
        f"  teach:     {step}",
        f"  tracking:  {_tracking(doc)}",
        f"  averaging: {_pending(doc.get('pending'))}",
    ]
    result = _recorded(doc.get("last_result"))
    if result:
        lines.append(f"  last result: {result}")
    error = _recorded(doc.get("last_error"))
    if error:
        lines.append(f"  last error:  {error}")
    reference = doc.get("reference")
    if isinstance(reference, dict):
        lines.append(f"  reference: {reference.get('tracker', '?')} {reference.get('state', '?')}")
    return "\n".join(lines)
