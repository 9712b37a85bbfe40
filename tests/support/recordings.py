"""A simulated homing session under ``tracker-homing record``: the recording the record/replay
tests and the MCAP interop test read."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Any

from tracker_homing.contract.keys import TrackerKeys

from .cli import CliProcess, stopped_within
from .service import served
from .sessions import Collector

KEYS = TrackerKeys("tracker", "vive1")
ZERO_AT = (0.1, 0.1, 0.05)
FINAL_AT = (0.3, -0.2, 0.1)


def record_homing_session(folder: Path, path: Path) -> tuple[dict[str, Any], list[bytes]]:
    """A homing session under the recorder: (the calibration it left, the raw payloads the
    simulator published while the recorder ran)."""
    with (
        served(folder) as cell,
        Collector(cell.session, KEYS.raw, capacity=100_000) as raw,
        Collector(cell.session, KEYS.commands) as events,
    ):
        recorder = CliProcess("record", "-o", str(path), "--connect", cell.connect)
        try:
            for stream in ("raw", "homed", "status"):
                recorder.wait_stderr(f"recording {KEYS.base}/{stream}$")
            cell.session.put(KEYS.cmd("reset"), b"")
            events.wait_for(1)
            cell.home()
            cell.move(ZERO_AT)
            ok, reply = cell.command("zero")
            assert ok, reply
            first = cell.move(FINAL_AT)
            cell.homed_after(100, first)
            stopped_within(recorder, signal.SIGINT, 0)
        finally:
            recorder.kill()
        return cell.calibration(), [item.payload for item in raw.items()]
