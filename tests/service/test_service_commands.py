"""Command refusals, bad requests and put-triggered commands of `tracker-homing serve`.

Each refusal goes through the CLI (exit 1, the error JSON on stdout, the message on
stderr) or a Zenoh get (``reply_err``), and leaves the state as it was.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from support.service import TEACH_POINTS, TEACH_ROTATIONS, Cell, finish_cli, served

N = 30
SERVE = ["--avg-samples", str(N)]
HOLD_S = 120.0
"""How long a held teach may wait for its samples: the test runs CLI commands meanwhile, each
a Python process whose start alone takes seconds on a loaded machine, so the service's
default averaging timeout (10 s) must not end the hold first."""


def _refused(result: tuple[int, Any, str], code: str) -> dict[str, Any]:
    exit_code, reply, stderr = result
    assert exit_code == 1, (exit_code, reply, stderr)
    assert isinstance(reply, dict) and reply["ok"] is False and reply["error"] == code, reply
    assert reply["message"] in stderr
    return reply


def _error(reply: tuple[bool, Any], code: str) -> dict[str, Any]:
    ok, doc = reply
    assert ok is False and isinstance(doc, dict), reply
    assert doc["ok"] is False and doc["error"] == code, doc
    return doc


def test_too_close_is_refused_and_the_point_can_be_retaught(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        cell.teach_at(TEACH_POINTS[0])
        cell.move((0.01, 0.0, 0.0))  # 10 mm from P1, limit 20 mm
        reply = _refused(cell.cli("teach"), "too_close")
        assert reply["command"] == "teach" and reply["tracker"] == "vive1"
        status = cell.status()
        assert status["teach_point_order"] == 1 and status["last_error"]["error"] == "too_close"
        assert cell.teach_at(TEACH_POINTS[1])["point"] == 2


def test_collinear_p3_is_refused(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        cell.teach_at(TEACH_POINTS[0])
        cell.teach_at(TEACH_POINTS[1])
        cell.move((0.3, 0.01, 0.0))  # 1.9 deg from the X axis, limit 5 deg
        _error(cell.command("teach"), "collinear")
        status = cell.status()
        assert status["teach_point_order"] == 2 and status["home_done"] is False
        assert not (tmp_path / "vive1.json").exists()
        assert cell.teach_at(TEACH_POINTS[2])["home_done"] is True


def test_moved_during_the_window_is_refused(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        cell.sim.pause()
        mark = cell.statuses["vive1"].mark()
        teach = cell.start_cli("teach")
        cell.wait_pending(start=mark)
        # Exactly the window: half at the pose, half 20 mm along X_c (RMS spread 10 mm > 5 mm).
        cell.sim.jump((0.02, 0.0, 0.0), after_samples=N // 2)
        cell.sim.send_samples(N)
        reply = _refused(finish_cli(teach), "moved")
        assert "moved" in reply["message"]
        status = cell.status()
        assert status["teach_point_order"] == 0 and status["waiting_for_avg"] is False
        cell.sim.resume()
        assert cell.teach_at(TEACH_POINTS[0])["point"] == 1


def test_busy_while_another_averaging_runs(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell, ThreadPoolExecutor(1) as pool:
        cell.sim.pause()
        mark = cell.statuses["vive1"].mark()
        held = pool.submit(cell.command, "teach", f"timeout={HOLD_S:g}", None, HOLD_S + 15.0)
        pending = cell.wait_pending(start=mark)["pending"]
        assert pending == {
            "command": "teach",
            "point": 1,
            "collected": 0,
            "target": N,
            "source": "query",
        }
        _refused(cell.cli("teach"), "busy")
        _refused(cell.cli("load"), "busy")
        _error(cell.command("zero"), "busy")
        cell.sim.resume()
        ok, reply = held.result(timeout=15)
        assert ok is True and reply["point"] == 1, reply


def test_reset_cancels_a_held_teach(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell, ThreadPoolExecutor(1) as pool:
        cell.home()
        cell.sim.pause()
        mark = cell.statuses["vive1"].mark()
        held = pool.submit(cell.command, "teach", f"timeout={HOLD_S:g}", None, HOLD_S + 15.0)
        cell.wait_pending(start=mark)
        code, reply, err = cell.cli("reset")
        assert code == 0 and reply["home_done"] is False, (reply, err)
        doc = _error(held.result(timeout=15), "cancelled")
        assert doc["command"] == "teach" and "reset" in doc["message"]
        status = cell.status()
        assert status["pending"] is None and status["teach_point_order"] == 0
        assert (tmp_path / "vive1.json").exists(), "reset must not touch the file"


def test_timeout_without_samples_query_parameter(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        cell.sim.pause()
        doc = _error(cell.command("teach", "timeout=0.3"), "timeout")
        assert f"0 of {N}" in doc["message"]
        status = cell.status()
        assert status["last_error"]["error"] == "timeout" and status["pending"] is None
        assert status["teach_point_order"] == 0 and status["waiting_for_avg"] is False


def test_timeout_without_samples_service_option(tmp_path: Path) -> None:
    # The CLI always asks for its own window (?timeout=), so the service's option is seen by
    # a query without one; the CLI's window is tested in tests/cli.
    with served(tmp_path, [*SERVE, "--avg-timeout-s", "0.3"]) as cell:
        cell.sim.pause()
        doc = _error(cell.command("teach", "samples=5"), "timeout")
        assert "0 of 5" in doc["message"]
        _error(cell.command("zero"), "timeout")
        assert cell.status()["zero_done"] is False
        reply = _refused(cell.cli("zero", "--timeout", "2.4"), "timeout")  # window 1.8 s
        assert "zero" in reply["message"]


def test_unknown_tracker_and_bad_requests(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        reply = _refused(cell.cli("status", tracker="nope"), "unknown_tracker")
        assert "vive1" in reply["message"]
        _refused(cell.cli("teach", tracker="nope"), "unknown_tracker")
        _error(cell.get("tracker/nope/cmd/teach"), "unknown_tracker")
        _error(cell.get("tracker/nope/calibration"), "unknown_tracker")
        _error(cell.get("tracker/bad.id/status"), "bad_request")
        _error(cell.get("tracker/vive1/cmd/dance"), "bad_request")
        _error(cell.command("teach", "samples=abc"), "bad_request")
        _error(cell.command("teach", "samples=0"), "bad_request")
        _error(cell.command("teach", "colour=red"), "bad_request")
        _error(cell.command("reset", "samples=5"), "bad_request")
        # An invalid id is refused by the CLI itself, before any query: a usage error.
        code, _, stderr = cell.cli("status", tracker="../etc")
        assert code == 2 and "--tracker: invalid tracker id" in stderr
        status = cell.status()
        assert status["teach_point_order"] == 0 and status["last_error"]["error"] == "bad_request"


def _put_teach(cell: Cell, point: int) -> dict[str, Any]:
    """Falling edges (false, 0) then a rising edge (true) on cmd/teach; returns the status."""
    key = cell.keys().cmd("teach")
    before = cell.status()["last_result"]
    mark = cell.statuses["vive1"].mark()
    for payload in (b"false", b"0", b"true"):
        cell.session.put(key, payload)
    started = cell.wait_pending(start=mark)
    assert started["pending"]["source"] == "put" and started["pending"]["point"] == point
    return cell.wait_status(
        lambda d: d["pending"] is None and d["last_result"] not in (None, before),
        start=mark,
        what=f"teach P{point} done",
    )


def test_put_triggered_commands(tmp_path: Path) -> None:
    with served(tmp_path, SERVE) as cell:
        for point, (p, q) in enumerate(zip(TEACH_POINTS, TEACH_ROTATIONS, strict=True), 1):
            cell.move(p, q)
            status = _put_teach(cell, point)
            assert status["teach_point_order"] == point
            assert status["last_result"]["command"] == "teach"
            assert status["last_result"]["point"] == point
            # Had false or 0 triggered, the teach they started would have made true busy.
            assert status["last_error"] is None
        assert status["home_done"] is True and (tmp_path / "vive1.json").exists()

        # A refusal shows as last_error; the state stays (a new sequence, P1 stored).
        cell.move(TEACH_POINTS[0])
        assert _put_teach(cell, 1)["teach_point_order"] == 1
        cell.move((0.005, 0.0, 0.0))
        mark = cell.statuses["vive1"].mark()
        cell.session.put(cell.keys().cmd("teach"), b"1")
        status = cell.wait_status(lambda d: d["last_error"] is not None, start=mark)
        assert status["last_error"]["error"] == "too_close" and status["teach_point_order"] == 1
        assert status["home_done"] is True  # the old homing stays until a new P3

        # reset: false is ignored, any other payload (here an empty one) triggers.
        reset = cell.keys().cmd("reset")
        cell.session.put(reset, b"false")
        assert cell.status()["home_done"] is True
        mark = cell.statuses["vive1"].mark()
        cell.session.put(reset, b"")
        status = cell.wait_status(lambda d: d["home_done"] is False, start=mark)
        assert status["last_result"]["command"] == "reset" and status["teach_point_order"] == 0
