"""Crash and shutdown of `tracker-homing serve`: SIGKILL keeps the calibration, SIGTERM is clean."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from support.service import ServiceProcess, finish_cli, open_cell, served
from support.sessions import Collector

N = 30
SERVE = ["--avg-samples", str(N)]
FIELDS = ("position", "orientation")


def _assert_same(a: dict[str, Any], b: dict[str, Any], tol: float = 1e-9) -> None:
    assert a["seq"] == b["seq"] and a["stamp"] == b["stamp"]
    for key in ("frame", "home_done", "zero_done", "teach_point_order"):
        assert a[key] == b[key], (key, a[key], b[key])
    for field in FIELDS:
        for axis, value in a[field].items():
            assert b[field][axis] == pytest.approx(value, abs=tol), (field, axis)
    for row_a, row_b in zip(a["rotmat"], b["rotmat"], strict=True):
        assert row_b == pytest.approx(row_a, abs=tol)
    assert b["zyx_deg"] == pytest.approx(a["zyx_deg"], abs=1e-7)


def test_sigkill_then_restart_serves_the_same_homed_poses(tmp_path: Path) -> None:
    with ServiceProcess(tmp_path, SERVE) as first, open_cell(first, first.endpoint) as cell:
        cell.home()
        cell.move((0.1, 0.1, 0.05))
        code, reply, err = cell.cli("zero")
        assert code == 0 and reply["zero_done"] is True, (reply, err)
        cell.move((0.3, 0.2, 0.1), (0.8775825618903728, 0.0, 0.479425538604203, 0.0))
        cell.sim.pause()
        payloads = cell.draw(100)
        before = cell.burst(payloads)
        assert all(d["frame"] == "homed" and d["zero_done"] for d in before)
        first.kill()
        assert first.proc is not None and first.proc.returncode == -signal.SIGKILL

    with ServiceProcess(tmp_path, SERVE) as second, open_cell(second, second.endpoint) as cell:
        cell.sim.pause()  # only the recorded samples from here on
        second.wait_for_log("calibration loaded from")
        status = cell.status()
        assert status["home_done"] and status["zero_done"] and status["teach_point_order"] == 3
        assert status["last_result"] is None  # nothing was taught by this process
        after = cell.burst(payloads)
        for a, b in zip(before, after, strict=True):
            _assert_same(a, b)


def test_sigterm_while_a_teach_is_held(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        alive = Collector(cell.session, cell.keys().alive, liveliness=True)
        alive.wait_for(1)
        cell.sim.pause()
        mark = cell.statuses["vive1"].mark()
        teach = cell.start_cli("teach", "--timeout", "30")
        cell.wait_pending(start=mark)
        proc = cell.service.proc
        assert proc is not None
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        try:
            exit_code = proc.wait(2.0)  # the contract: exit 0 within 2 s
        except subprocess.TimeoutExpired:
            pytest.fail("the service did not exit within 2 s of SIGTERM")
        print(f"service exited {time.monotonic() - sent:.3f} s after SIGTERM")
        assert exit_code == 0
        code, reply, stderr = finish_cli(teach)
        assert code == 1 and reply["error"] == "shutting_down", (code, reply, stderr)
        assert reply["command"] == "teach" and reply["message"] in stderr
        alive.wait_for_match(lambda r: r.kind == "DELETE", what="the token to go")
        alive.close()
        cell.service.wait_for_log("stopped")
