"""Crash and shutdown of `tracker-homing serve`: SIGKILL keeps the calibration, SIGTERM is
clean; a restart with other parameters or through a symbolic link keeps the homing usable."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import pytest

from support.processes import signal_and_time
from support.service import ServiceProcess, finish_cli, open_cell, served
from support.sessions import Collector
from tracker_homing.contract.calibration import Homing
from tracker_homing.io.calibration_store import load_calibration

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
        # The contract: exit 0 within 2 s, counted without the time the service waited for a
        # CPU that a loaded machine gave to other processes (signal_and_time).
        exit_code, took = signal_and_time(proc, signal.SIGTERM, 30.0)
        assert exit_code is not None, "the service did not exit within 30 s of SIGTERM"
        print(f"service exited {took:.3f} s after SIGTERM (without its wait for a CPU)")
        assert took < 2.0, f"the service took {took:.3f} s to exit after SIGTERM"
        assert exit_code == 0
        code, reply, stderr = finish_cli(teach)
        assert code == 1 and reply["error"] == "shutting_down", (code, reply, stderr)
        assert reply["command"] == "teach" and reply["message"] in stderr
        alive.wait_for_match(lambda r: r.kind == "DELETE", what="the token to go")
        alive.close()
        cell.service.wait_for_log("stopped")


def test_a_homing_taught_under_other_parameters_stays_usable(tmp_path: Path) -> None:
    """Homed with |P1P2| = 0.5 m under the default 0.02 m minimum, restarted with 0.6 m and a
    spread limit below the taught windows' spreads: the file loads, status names the taught
    parameters, and zero saves (the homing keeps its parameters in the file, the zero is
    taken under the new ones)."""
    with served(tmp_path, SERVE) as cell:
        cell.home()
    taught = load_calibration(tmp_path / "vive1.json", "vive1")
    assert isinstance(taught.homing, Homing) and taught.homing.quality.p1_p2_m < 0.6
    windows = (taught.homing.p1, taught.homing.p2, taught.homing.p3)
    spread_mm = round(min(w.spread_mm for w in windows) / 2.0, 2)  # every window is beyond it
    assert spread_mm >= 0.05, windows
    stricter = [*SERVE, "--min-point-distance-m", "0.6", "--max-spread-mm", str(spread_mm)]
    with served(tmp_path, stricter, noise_mm=0.01) as cell:  # a zero within the new limit
        cell.service.wait_for_log("calibration loaded from")
        cell.move((0.1, 0.1, 0.05))
        code, reply, err = cell.cli("zero")
        assert code == 0 and reply["zero_done"] is True, (reply, err)
        status = cell.status()
        assert status["home_done"] is True and status["last_error"] is None, status
        assert status["parameters"]["min_point_distance_m"] == 0.6
        assert status["taught_parameters"] == taught.parameters.model_dump(mode="json")
        line = cell.service.wait_for_log("taught with other parameters")
        assert "min_point_distance_m 0.02 (now 0.6)" in line, line
        assert f"max_spread_mm 5.0 (now {spread_mm})" in line, line
    saved = load_calibration(tmp_path / "vive1.json", "vive1")
    assert saved.homing == taught.homing  # the points and the parameters they were taught under
    assert saved.parameters.min_point_distance_m == 0.6 and saved.zero is not None
    with served(tmp_path, stricter, noise_mm=0.01) as cell:
        status = cell.status()
        assert status["home_done"] and status["zero_done"] and status["last_error"] is None
        assert status["taught_parameters"]["min_point_distance_m"] == 0.02
        ok, reply = cell.command("teach")  # a new homing is taught under the new parameters
        assert ok and reply["point"] == 1, reply
    with served(tmp_path, SERVE) as cell:  # back to the taught parameters: nothing differs
        assert cell.status()["taught_parameters"] is None


def test_saves_write_through_a_symlinked_calibration_file(tmp_path: Path) -> None:
    """The link points to persistent storage: a homing and a zero replace the file there
    (its .bak beside it), the link stays, and a restart through a fresh link serves it."""
    storage, cells = tmp_path / "storage", tmp_path / "cells"
    storage.mkdir()
    cells.mkdir()
    link, target = cells / "vive1.json", storage / "vive1.json"
    link.symlink_to(target)  # dangling until the first save
    with ServiceProcess(cells, SERVE) as service, open_cell(service, service.endpoint) as cell:
        cell.home()
        assert link.is_symlink() and load_calibration(target, "vive1").homing is not None
        homed = load_calibration(target, "vive1")
        cell.move((0.1, 0.1, 0.05))
        code, reply, err = cell.cli("zero")
        assert code == 0 and reply["zero_done"] is True, (reply, err)
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert f"{link} is a symbolic link to {target}" in "\n".join(service.lines)
    assert sorted(os.listdir(cells)) == ["vive1.json"]
    assert sorted(os.listdir(storage)) == [  # the history beside the file written too
        "vive1.json",
        "vive1.json.bak",
        "vive1.json.history.jsonl",
    ]
    assert load_calibration(storage / "vive1.json.bak", "vive1") == homed
    on_disk = load_calibration(target, "vive1")
    assert on_disk.zero is not None
    link.unlink()
    link.symlink_to(target)  # a fresh link, as a new container would make
    with ServiceProcess(cells, SERVE) as service, open_cell(service, service.endpoint) as cell:
        service.wait_for_log("calibration loaded from")
        assert cell.calibration() == on_disk.model_dump(mode="json")
