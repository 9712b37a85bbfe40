"""The service says which per-sample kernel it runs, once in its log and in every status
(issue 23), and serves the same homed poses with either (the suite runs with each:
``pytest --kernel=native|python``)."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from support.service import ServiceProcess
from support.sessions import Collector, get_json, open_session

KERNEL_ENV = "TRACKER_HOMING_KERNEL"


def expected_kernel() -> str:
    """What this run asked for (conftest's --kernel): auto is native when it is installed."""
    choice = os.environ.get(KERNEL_ENV, "auto")
    if choice != "auto":
        return choice
    return "native" if importlib.util.find_spec("tracker_homing_native") else "python"


def test_the_kernel_is_said_in_the_log_and_the_status(tmp_path: Path) -> None:
    kernel = expected_kernel()
    with ServiceProcess(tmp_path) as service:
        lines = [line for line in service.lines if "sample kernel:" in line]
        assert len(lines) == 1, lines
        assert f"sample kernel: {kernel} (" in lines[0]
        with open_session("client", connect=[service.endpoint]) as session:
            ((ok, status),) = get_json(session, "tracker/vive1/status", timeout_s=15.0)
            assert ok and status["kernel"] == kernel
            with Collector(session, "tracker/vive1/homed") as homed:
                # a half turn about y: R = diag(-1, 1, -1), ZYX angles (180, 0, 180)
                session.put("tracker/vive1/raw", RAW)
                (pose,) = [item.json() for item in homed.wait_for(1, timeout_s=15.0)]
        assert pose["position"] == {"x": 0.25, "y": -1.0, "z": 3e-7}
        assert pose["orientation"] == {"x": 0.0, "y": 1.0, "z": 0.0, "w": 0.0}
        assert pose["rotmat"] == [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]
        assert pose["zyx_deg"] == [180.0, 0.0, 180.0]
        assert pose["seq"] == 1 and pose["frame"] == "raw"


RAW = b'{"position":{"x":0.25,"y":-1,"z":3e-7},"orientation":{"w":0,"x":0,"y":1,"z":0}}'
