"""What a careless user or a hostile sender does to the service (issue: hardening).

Each test drives a real ``tracker-homing serve`` process over Zenoh on loopback and would fail
on the service as it was before the fix it checks: a stray file in the calibration folder, two
cells sharing one file (the second never moves the first's aside), two services for one
tracker, put payloads that only look like triggers, a teach that is cancelled, a verify, a
reset then zero that must keep the homing's file as ``.bak``.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from support.processes import LoggedProcess
from support.service import CLI, ServiceProcess, open_cell, served
from support.sessions import free_port, get_json, open_session, wait_until
from tracker_homing.contract.keys import TrackerKeys
from tracker_homing.io.calibration_store import load_calibration

ARGS = ["--avg-samples", "20"]


@pytest.mark.parametrize(
    "stray",
    [".vive1.json.99999999999.x.tmp", ".vive1.json.²³.x.tmp", ".vive1.json.bak.9" * 3 + ".tmp"],
)
def test_a_stray_temp_file_never_stops_the_tracker(stray: str, tmp_path: Path) -> None:
    (tmp_path / stray).write_text("junk")
    with served(tmp_path, ARGS) as cell:
        replies = cell.home()  # P3's save sweeps the folder: it must still reply ok
        assert replies[-1]["point"] == 3
        first = cell.sim.samples_sent
        poses = cell.homed_after(5, first)
        assert all(p["frame"] == "homed" for p in poses)
        ok, reset = cell.command("reset")
        assert ok, reset
        cell.home()  # and again: the tracker is not dead after the first sweep
    log = "\n".join(cell.service.lines)
    assert "Traceback" not in log, log
    assert (tmp_path / stray).exists()  # not ours to remove: its pid field is not a pid


def test_two_cells_never_share_a_calibration_file(tmp_path: Path) -> None:
    """The default path holds the prefix; it is relative to the working folder, so the
    service logs the absolute path and status gives it."""
    env_cwd = tmp_path / "cwd"
    env_cwd.mkdir()
    ports = free_port(), free_port()
    procs = []
    for prefix, port in zip(("cellA", "cellB"), ports, strict=True):
        procs.append(
            LoggedProcess(
                [*CLI, "serve", "--prefix", prefix, "--listen", f"tcp/127.0.0.1:{port}"],
                cwd=env_cwd,
            )
        )
    try:
        for proc in procs:
            proc.wait_for_log(" under ", 30.0)
        a = env_cwd / "calibration" / "cellA" / "vive1.json"
        b = env_cwd / "calibration" / "cellB" / "vive1.json"
        for proc, file in zip(procs, (a, b), strict=True):
            proc.wait_for_log(f"no calibration file {file} yet", 5.0)
            proc.wait_for_log(f"is relative to the working folder {env_cwd} ", 5.0)
        with open_session("client", connect=[f"tcp/127.0.0.1:{ports[0]}"]) as session:
            replies = get_json(session, "cellA/vive1/status")
            assert replies and replies[0][1]["calibration_path"] == str(a)
        with open_session("client", connect=[f"tcp/127.0.0.1:{ports[1]}"]) as session:
            replies = get_json(session, "cellB/vive1/status")
            assert replies and replies[0][1]["calibration_path"] == str(b)
    finally:
        for proc in procs:
            assert proc.stop() == 0, proc.log()
    assert not a.exists() and not b.exists()


def test_a_file_of_another_prefix_stops_the_second_cell_at_start(tmp_path: Path) -> None:
    """Two cells given one path template: B never moves A's file aside; it exits 2 naming
    the file and the prefix it belongs to, and A's file is untouched."""
    with served(tmp_path, [*ARGS, "--prefix", "cellA"], prefix="cellA") as cell:
        cell.home()
    file, history = tmp_path / "vive1.json", tmp_path / "vive1.json.history.jsonl"
    theirs, their_history = file.read_bytes(), history.read_bytes()
    assert load_calibration(file, "vive1", "cellA").homing is not None
    second = LoggedProcess(
        [
            *CLI,
            "serve",
            "--prefix",
            "cellB",
            "--calibration-path",
            str(tmp_path / "{id}.json"),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
        ]
    )
    try:
        code = second.wait_exit(20.0)
    finally:
        second.stop()
    log = second.log()
    assert code == 2, log
    assert f"calibration file {file} belongs to prefix 'cellA', not 'cellB'" in log, log
    assert "Traceback" not in log, log
    assert file.read_bytes() == theirs and history.read_bytes() == their_history
    assert sorted(p.name for p in tmp_path.iterdir()) == [file.name, history.name]


def test_a_file_of_another_prefix_is_never_moved_aside_by_a_save(tmp_path: Path) -> None:
    """Both cells started before either had a file: B's save is refused by name, A's file
    stays, and nothing is moved aside."""
    cell_b = ServiceProcess(tmp_path, [*ARGS, "--prefix", "cellB"])
    with served(tmp_path, [*ARGS, "--prefix", "cellA"], prefix="cellA") as cell_a, cell_b:
        cell_a.home()
        file = tmp_path / "vive1.json"
        theirs = file.read_bytes()
        with open_cell(cell_b, cell_b.endpoint, prefix="cellB") as cell:
            cell.move((0.1, 0.0, 0.0))
            ok, reply = cell.command("zero")
            assert not ok and reply["error"] == "save_failed", reply
            assert str(file) in reply["message"] and "prefix 'cellA'" in reply["message"], reply
            assert cell.status()["zero_done"] is False
        assert file.read_bytes() == theirs
        assert not any(".invalid-" in p.name for p in tmp_path.iterdir())
        assert cell_a.status()["home_done"] is True


def test_a_second_service_for_the_same_tracker_exits_2_naming_the_first(tmp_path: Path) -> None:
    first = ServiceProcess(tmp_path / "a", ARGS)
    with first, open_session("client", connect=[first.endpoint]) as session:
        info = get_json(session, "tracker/vive1/status")[0][1]["service"]
        second = LoggedProcess(
            [
                *CLI,
                "serve",
                "--calibration-path",
                str(tmp_path / "b" / "{id}.json"),
                "--listen",
                f"tcp/127.0.0.1:{free_port()}",
                "--connect",
                first.endpoint,
            ]
        )
        # The 5 s are for the check, not for the start of a Python process (its imports
        # alone take seconds on a loaded machine): they run from the line the service logs
        # just before it opens its Zenoh session, after every import.
        second.wait_for_log(" session: listening on ", 60.0)
        started = time.monotonic()
        code = second.wait_exit(5.0)
        took = time.monotonic() - started
        log = second.log()
        assert code == 2, log
        assert info["zid"] in log and info["host"] in log and "already served" in log, log
        assert "Traceback" not in log, log
        print(f"second service exited 2 after {took:.2f} s")
        # The first one still serves, alone.
        replies = get_json(session, "tracker/vive1/status", timeout_s=5.0)
        assert [ok for ok, _ in replies] == [True], replies


def test_of_two_services_started_together_one_gives_way(tmp_path: Path) -> None:
    ports = free_port(), free_port()
    cmds = [
        [
            *CLI,
            "serve",
            "--calibration-path",
            str(tmp_path / name / "{id}.json"),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--connect",
            f"tcp/127.0.0.1:{other}",
        ]
        for name, port, other in (("a", ports[0], ports[1]), ("b", ports[1], ports[0]))
    ]
    procs = [LoggedProcess(cmd) for cmd in cmds]
    try:
        codes = wait_until(
            lambda: [c for c in (p.proc.poll() for p in procs) if c is not None] or None,
            20.0,
            0.05,
            "one of the two services to give way",
        )
        assert codes == [2], [p.log() for p in procs]
        survivor = next(p for p in procs if p.proc.poll() is None)
        with open_session("client", connect=[f"tcp/127.0.0.1:{ports[procs.index(survivor)]}"]) as s:
            replies = get_json(s, "tracker/vive1/status", timeout_s=5.0)
            assert [ok for ok, _ in replies] == [True], replies
    finally:
        for p in procs:
            p.stop()


TRIGGERS = [b"", b"true", b"1"]
FALLING = [b"false", b"0", b"null"]
INVALID = [b"\x00", b"FALSE", b"False", b"True", b"yes", b"2", b'"1"', b"[]"]


def test_only_trigger_values_run_a_put_command(tmp_path: Path) -> None:
    with served(tmp_path, ARGS) as cell:
        key = cell.keys().cmd("reset")
        publisher = cell.session.declare_publisher(key)
        for payload in [*FALLING, *INVALID]:
            publisher.put(payload)
        wait_until(
            lambda: cell.status()["puts"]["invalid"] == len(INVALID) or None,
            10.0,
            0.05,
            "the invalid puts to be counted",
        )
        status = cell.status()
        assert status["puts"] == {
            "executed": 0,
            "falling_edge": len(FALLING),
            "invalid": len(INVALID),
            "not_put": 0,
        }
        assert status["last_result"] is None  # nothing ran
        for payload in TRIGGERS:
            publisher.put(payload)
        wait_until(
            lambda: cell.status()["puts"]["executed"] == len(TRIGGERS) or None,
            10.0,
            0.05,
            "the triggers to run",
        )
        assert cell.status()["last_result"]["command"] == "reset"
        publisher.undeclare()


def test_a_delete_on_a_command_key_runs_nothing(tmp_path: Path) -> None:
    """Only puts and gets are commands (contract §11): a DELETE is ignored and counted."""
    with served(tmp_path, ARGS) as cell:
        cell.home()
        key = cell.keys().cmd("reset")
        deletes = 3
        for _ in range(deletes):
            cell.session.delete(key)
        # barrier: a falling edge on the same key from the same session arrives after them
        cell.session.put(key, b"false")
        wait_until(
            lambda: cell.status()["puts"]["falling_edge"] == 1 or None,
            10.0,
            0.05,
            "the falling edge after the deletes to be counted",
        )
        status = cell.status()
        assert status["puts"] == {
            "executed": 0,
            "falling_edge": 1,
            "invalid": 0,
            "not_put": deletes,
        }
        assert status["home_done"] is True  # the reset did not run
        assert status["last_result"]["command"] == "teach", status["last_result"]


def test_cancel_ends_a_held_teach_and_the_point_is_not_stored(tmp_path: Path) -> None:
    with served(tmp_path, ARGS) as cell:
        cell.sim.pause()
        mark = cell.statuses["vive1"].mark()
        teach = cell.start_cli("teach", "--timeout", "30")
        cell.wait_pending(start=mark)
        ok, reply = cell.command("cancel")
        assert ok and reply["cancelled"] == "teach P1", reply
        code, held, err = _finish(teach)
        assert code == 1 and held["error"] == "cancelled", (code, held, err)
        status = cell.status()
        assert status["pending"] is None and status["teach_point_order"] == 0
        ok, reply = cell.command("cancel")  # nothing pending: an ok no-op
        assert ok and reply["cancelled"] is None, reply
        cell.sim.resume()
        assert cell.teach_at((0.0, 0.0, 0.0))["point"] == 1  # the same point is taught


def _finish(proc: subprocess.Popen[str]) -> tuple[int, dict[str, object], str]:
    out, err = proc.communicate(timeout=30)
    return proc.returncode, json.loads(out), err


def test_verify_at_the_taught_points_and_after_a_move(tmp_path: Path) -> None:
    with served(tmp_path, ARGS) as cell:
        cell.home()
        before = load_calibration(tmp_path / "vive1.json", "vive1")
        cell.move((0.5, 0.0, 0.0))
        ok, reply = cell.command("verify", "point=2")
        assert ok, reply
        assert reply["point"] == 2 and reply["within_tolerance"] is True, reply
        assert reply["deviation_mm"] < 1.0, reply  # 20 samples of 0.3 mm noise
        cell.move((0.5, 0.004, 0.0))
        ok, reply = cell.command("verify", "point=2")
        assert ok and reply["within_tolerance"] is False, reply
        assert abs(reply["deviation_c_mm"]["y"] - 4.0) < 1.0, reply
        status = cell.status()
        assert status["verify"]["deviation_mm"] == reply["deviation_mm"]
        assert load_calibration(tmp_path / "vive1.json", "vive1") == before  # never saved


def test_reset_then_zero_keeps_the_homing_as_bak(tmp_path: Path) -> None:
    with served(tmp_path, ARGS) as cell:
        cell.home()
        homed = load_calibration(tmp_path / "vive1.json", "vive1")
        ok, _ = cell.command("reset")
        assert ok
        ok, reply = cell.command("zero")
        assert ok and reply["home_done"] is False, reply
    assert load_calibration(tmp_path / "vive1.json", "vive1").homing is None
    assert load_calibration(tmp_path / "vive1.json.bak", "vive1") == homed


def test_a_huge_put_is_refused_before_it_is_copied(tmp_path: Path) -> None:
    with served(tmp_path, ARGS) as cell:
        pid = cell.service.proc.pid if cell.service.proc else 0
        before = _rss_mb(pid)
        publisher = cell.session.declare_publisher(
            cell.keys().raw, congestion_control=zenoh.CongestionControl.BLOCK
        )
        publisher.put(b" " * (256 << 20))
        publisher.put(b" " * (1 << 20))  # over the 64 KiB limit, within what Zenoh delivers
        wait_until(
            lambda: cell.status()["samples"]["rejected_by_reason"].get("too_large") or None,
            20.0,
            0.05,
            "the 1 MiB payload to be counted",
        )
        after = _rss_mb(pid)
        print(f"service RSS {before:.0f} -> {after:.0f} MB after a 256 MB and a 1 MB put")
        assert after - before < 100, (before, after)  # it was ~600 MB when copied
        first = cell.sim.samples_sent
        assert cell.homed_after(3, first)
        publisher.undeclare()


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


def test_keys_of_the_service_are_declared_under_its_prefix_only(tmp_path: Path) -> None:
    with served(tmp_path, ARGS) as cell:
        keys = TrackerKeys("tracker", "vive1")
        assert get_json(cell.session, keys.status)
        assert os.path.exists(tmp_path) and not (tmp_path / "vive1.json").exists()
