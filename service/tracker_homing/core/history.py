"""The calibration history as ``cmd/history`` lists it (contract §10): oldest first, each
entry with the change of frame since the one before.

The change of two frames (R_bc, O_c in F_b) is the distance of their origins [mm] and the
angle of ``R_bc,beforeᵀ R_bc`` [deg]; it is null when either entry has no homing.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..contract.calibration import AnyHoming, HistoryEntry
from ..contract.payloads import HistoryItem, HistoryResult
from .rotations import angles_to_deg


def frame_change(before: AnyHoming, after: AnyHoming) -> tuple[float, float]:
    """How far ``after``'s origin is from ``before``'s [mm], and the angle between their
    rotations [deg]."""
    o_before = np.array(before.origin.as_tuple())
    o_after = np.array(after.origin.as_tuple())
    angle = angles_to_deg(np.array([after.r_bc]), np.array(before.r_bc))[0]
    return float(np.linalg.norm(o_after - o_before)) * 1000.0, float(angle)


def history_result(entries: Sequence[HistoryEntry]) -> HistoryResult:
    """The ``cmd/history`` reply of the history ``entries`` (oldest first)."""
    items: list[HistoryItem] = []
    previous = None
    for entry in entries:
        homing = entry.calibration.homing
        change = None if previous is None or homing is None else frame_change(previous, homing)
        items.append(
            HistoryItem(
                revision=entry.revision,
                saved_at=entry.saved_at,
                kind=entry.kind,
                method=entry.method,
                home_done=homing is not None,
                zero_done=entry.calibration.zero is not None,
                quality=entry.quality,
                uncertainty=entry.uncertainty,
                tool=entry.tool,
                change_mm=None if change is None else change[0],
                change_deg=None if change is None else change[1],
            )
        )
        previous = homing
    latest = f", the latest revision {entries[-1].revision}" if entries else ""
    return HistoryResult(
        ok=True,
        command="history",
        message=f"{len(entries)} saved calibrations{latest}",
        entries=items,
    )
