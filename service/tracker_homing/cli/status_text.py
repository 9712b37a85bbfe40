"""`tracker-homing status` on a terminal: a short summary of the status document in words."""

from __future__ import annotations

from ..contract.payloads import PendingCommand, RecordedFailure, RecordedResult, Status

_NEXT_STEP = {
    0: "teach P1 next: the tracker at the origin of the cell frame",
    1: "P1 taught; teach P2 next: a point on the +X axis",
    2: "P1 and P2 taught; teach P3 next: any point on the +Y side of the X axis",
    3: "P1, P2 and P3 taught: homed; a teach starts a new sequence at P1",
}


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _age(seconds: float | None) -> str:
    if seconds is None:
        return "no sample yet"
    if seconds < 1.0:
        return f"last sample {seconds * 1000:.0f} ms ago"
    return f"last sample {seconds:.1f} s ago"


def _tracking(status: Status) -> str:
    samples = status.samples
    parts = [
        status.tracking,
        _age(status.last_sample_age_s),
        f"{samples.accepted} samples accepted, {samples.rejected} rejected",
    ]
    if status.lost_count:
        parts.append(f"lost {status.lost_count} time(s)")
    if status.duplicate_feed:
        parts.append("TWO FEEDS on raw (duplicate_feed): stop one")
    return ", ".join(parts)


def _pending(pending: PendingCommand | None) -> str:
    if pending is None:
        return "none"
    what = f"{pending.command} P{pending.point}" if pending.point else pending.command
    share = f" ({100 * pending.collected / pending.target:.0f} %)"
    return f"{what}: {pending.collected} of {pending.target} samples{share}"


def _recorded(entry: RecordedResult | RecordedFailure) -> str:
    return f"{entry.message} (at {entry.at.isoformat()})"


def format_status(status: Status) -> str:
    """A few lines for a person: frame and flags, teach progress and the next step,
    tracking, the averaging in progress, the last result and the last error."""
    order = status.teach_point_order
    step = _NEXT_STEP[order]
    if status.home_done and order != 3:
        step += " (the previous homing stays in force until P3)"
    lines = [
        f"{status.tracker}: frame {status.frame}, "
        f"homed {_yes(status.home_done)}, zeroed {_yes(status.zero_done)}",
        f"  teach:     {step}",
        f"  tracking:  {_tracking(status)}",
        f"  averaging: {_pending(status.pending)}",
    ]
    if status.last_result is not None:
        lines.append(f"  last result: {_recorded(status.last_result)}")
    if status.last_error is not None:
        lines.append(f"  last error:  {_recorded(status.last_error)}")
    if status.reference is not None:
        lines.append(f"  reference: {status.reference.tracker} {status.reference.state}")
    return "\n".join(lines)
